//! A picture of a step's state for the people who label it: PNG or JPEG bytes a worker sends
//! with a step (`Step.frame`), checked by their signature, and the PNG encoder that serves a
//! pixel run's own image observation as a frame.

use serde::{Deserialize, Serialize};

use super::error::FieldError;

/// The largest frame a step may carry. A 600 x 400 gymnasium render is 5 to 30 KB as PNG.
pub const MAX_FRAME_BYTES: usize = 1 << 20;

/// The frames a request's context shows before it, at most (and by default 4).
pub const MAX_CONTEXT_FRAMES: u32 = 16;
pub const DEFAULT_CONTEXT_FRAMES: u32 = 4;

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
const JPEG_SIGNATURE: &[u8] = &[0xFF, 0xD8, 0xFF];

/// What a frame's bytes encode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum MediaType {
    #[serde(rename = "image/png")]
    Png,
    #[serde(rename = "image/jpeg")]
    Jpeg,
}

impl MediaType {
    pub fn as_str(self) -> &'static str {
        match self {
            MediaType::Png => "image/png",
            MediaType::Jpeg => "image/jpeg",
        }
    }

    /// The type a stored name says (the store writes [`MediaType::as_str`]).
    pub fn parse(name: &str) -> Option<MediaType> {
        match name {
            "image/png" => Some(MediaType::Png),
            "image/jpeg" => Some(MediaType::Jpeg),
            _ => None,
        }
    }

    /// The type whose signature the bytes start with.
    fn sniff(data: &[u8]) -> Option<MediaType> {
        if data.starts_with(PNG_SIGNATURE) {
            Some(MediaType::Png)
        } else if data.starts_with(JPEG_SIGNATURE) {
            Some(MediaType::Jpeg)
        } else {
            None
        }
    }
}

/// An encoded image of at most [`MAX_FRAME_BYTES`] whose bytes are what its type says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub media_type: MediaType,
    pub data: Vec<u8>,
}

impl Frame {
    /// Checks a frame off the wire: its size, and that the data starts with the signature of
    /// `media_type` ("image/png", "image/jpeg", or empty for whichever the data's signature
    /// says). Errors name `frame.data` or `frame.media_type`.
    pub fn parse(data: Vec<u8>, media_type: &str) -> Result<Frame, FieldError> {
        if data.is_empty() {
            return Err(FieldError::new("frame.data", "is empty; leave frame unset"));
        }
        if data.len() > MAX_FRAME_BYTES {
            return Err(FieldError::new(
                "frame.data",
                format!(
                    "has {} bytes, more than the limit of {MAX_FRAME_BYTES}; send a smaller image (fewer pixels, or JPEG)",
                    data.len()
                ),
            ));
        }
        let sniffed = MediaType::sniff(&data);
        let media_type = if media_type.is_empty() {
            sniffed.ok_or_else(|| {
                FieldError::new(
                    "frame.data",
                    "starts with neither the PNG nor the JPEG signature",
                )
            })?
        } else {
            let declared = MediaType::parse(media_type).ok_or_else(|| {
                FieldError::new(
                    "frame.media_type",
                    format!(
                        "{} is not image/png or image/jpeg",
                        super::error::clip(media_type)
                    ),
                )
            })?;
            if sniffed != Some(declared) {
                return Err(FieldError::new(
                    "frame.data",
                    format!("does not start with the {} signature", declared.as_str()),
                ));
            }
            declared
        };
        Ok(Frame { media_type, data })
    }
}

/// `pixels` (row-major, `channels` bytes a pixel: 1 grey, 3 RGB, 4 RGBA) as a PNG file: 8 bits
/// a channel, no filter, the zlib stream in stored (uncompressed) deflate blocks. Bigger than
/// a compressed PNG, but a 96 x 96 x 3 observation is 28 KB and needs no codec crate.
pub fn encode_png(width: u32, height: u32, channels: u8, pixels: &[u8]) -> Option<Vec<u8>> {
    let colour_type = match channels {
        1 => 0u8,
        3 => 2,
        4 => 6,
        _ => return None,
    };
    let row = width as usize * channels as usize;
    if width == 0 || height == 0 || pixels.len() != row * height as usize {
        return None;
    }
    let mut raw = Vec::with_capacity((row + 1) * height as usize);
    for line in pixels.chunks(row) {
        raw.push(0); // filter: none
        raw.extend_from_slice(line);
    }
    let mut png = PNG_SIGNATURE.to_vec();
    let mut header = Vec::with_capacity(13);
    header.extend_from_slice(&width.to_be_bytes());
    header.extend_from_slice(&height.to_be_bytes());
    header.extend_from_slice(&[8, colour_type, 0, 0, 0]);
    chunk(&mut png, b"IHDR", &header);
    chunk(&mut png, b"IDAT", &zlib_stored(&raw));
    chunk(&mut png, b"IEND", &[]);
    Some(png)
}

fn chunk(png: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    png.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = png.len();
    png.extend_from_slice(kind);
    png.extend_from_slice(data);
    let crc = crc32(&png[start..]);
    png.extend_from_slice(&crc.to_be_bytes());
}

/// A zlib stream (RFC 1950) of stored deflate blocks (RFC 1951 §3.2.4), at most 65535 bytes
/// each, with the Adler-32 of `data`.
fn zlib_stored(data: &[u8]) -> Vec<u8> {
    let mut out = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = data.chunks(65_535).collect();
    for (i, block) in blocks.iter().enumerate() {
        out.push(u8::from(i + 1 == blocks.len()));
        let len = block.len() as u16;
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&(!len).to_le_bytes());
        out.extend_from_slice(block);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &byte in data {
        a = (a + u32::from(byte)) % 65_521;
        b = (b + a) % 65_521;
    }
    out.extend_from_slice(&((b << 16) | a).to_be_bytes());
    out
}

/// CRC-32 (ISO 3309, the one PNG chunks carry; ISO-HDLC in the crc crate's catalogue), by
/// a table built at compile time.
fn crc32(data: &[u8]) -> u32 {
    const CRC_32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    CRC_32.checksum(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_and_the_png_layout_are_the_standard_ones() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        let png = encode_png(2, 1, 3, &[255, 0, 0, 0, 0, 255]).expect("encodes");
        assert!(png.starts_with(PNG_SIGNATURE));
        // IHDR: 13 bytes, width 2, height 1, 8 bits, RGB; its CRC as zlib's crc32 gives it.
        assert_eq!(&png[8..16], b"\0\0\0\x0dIHDR");
        assert_eq!(&png[16..29], &[0, 0, 0, 2, 0, 0, 0, 1, 8, 2, 0, 0, 0]);
        assert_eq!(&png[29..33], &crc32(&png[12..29]).to_be_bytes());
        assert!(png.ends_with(b"IEND\xae\x42\x60\x82"));
        assert_eq!(encode_png(2, 2, 3, &[0; 6]), None, "too few pixels");
        assert_eq!(encode_png(1, 1, 2, &[0; 2]), None, "no such colour type");
    }

    #[test]
    fn frames_are_checked_by_their_signature_and_size() {
        let png = encode_png(1, 1, 1, &[7]).expect("encodes");
        assert_eq!(
            Frame::parse(png.clone(), "").expect("sniffed").media_type,
            MediaType::Png
        );
        assert_eq!(
            Frame::parse(png.clone(), "image/jpeg")
                .expect_err("wrong type")
                .field,
            "frame.data"
        );
        assert_eq!(
            Frame::parse(png, "image/gif").expect_err("no gif").field,
            "frame.media_type"
        );
        let jpeg = vec![0xFF, 0xD8, 0xFF, 0xE0, 0, 0];
        assert_eq!(
            Frame::parse(jpeg, "image/jpeg").expect("jpeg").media_type,
            MediaType::Jpeg
        );
        let big = [PNG_SIGNATURE, &vec![0; MAX_FRAME_BYTES]].concat();
        let err = Frame::parse(big, "image/png").expect_err("too big");
        assert_eq!(err.field, "frame.data");
        assert!(err.message.contains("limit of 1048576"), "{}", err.message);
        assert_eq!(
            Frame::parse(b"GIF89a".to_vec(), "")
                .expect_err("unknown")
                .field,
            "frame.data"
        );
    }
}

/// One frame of a context, by its step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameRef {
    pub step_id: i64,
    pub t: u32,
}
