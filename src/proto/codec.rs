//! The codec of every generated service and client (`codec_path` in `build.rs`): prost's
//! encoder unchanged, and a decoder that reports bytes which are not a valid message as
//! INVALID_ARGUMENT. tonic's prost codec says INTERNAL, which tells the sender that the
//! receiver failed rather than that the message was wrong.
//!
//! The decoder reads a message from one contiguous [`prost::bytes::Bytes`] taken out of tonic's buffer
//! (no copy): prost then reads each value off a plain slice, where through tonic's `DecodeBuf`
//! every value read was a call into `BytesMut`'s bookkeeping. A `StepBatch` of 256 steps is
//! thousands of such reads.
//!
//! A message over the size limit never reaches the codec: tonic's framing refuses it from its
//! length prefix, with OUT_OF_RANGE; [`over_limit`] gives it gRPC's code for a message larger
//! than the configured maximum, RESOURCE_EXHAUSTED.

use std::marker::PhantomData;

use prost::bytes::Buf;
use prost::Message;
use tonic::codec::{Codec, DecodeBuf, Decoder};
use tonic::{Code, Status};
use tonic_prost::{ProstCodec, ProstEncoder};

/// The most characters of prost's error a status carries.
const MAX_DETAIL_CHARS: usize = 200;

/// prost's encoding and a decoder whose failures are INVALID_ARGUMENT.
#[derive(Debug, Clone)]
pub struct WireCodec<T, U> {
    prost: ProstCodec<T, U>,
}

impl<T, U> Default for WireCodec<T, U> {
    fn default() -> Self {
        WireCodec {
            prost: ProstCodec::default(),
        }
    }
}

impl<T, U> Codec for WireCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = WireDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        self.prost.encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        WireDecoder {
            _message: PhantomData,
        }
    }
}

/// Decodes one `U`; bytes that are not one are INVALID_ARGUMENT, naming the message.
#[derive(Debug, Clone)]
pub struct WireDecoder<U> {
    _message: PhantomData<U>,
}

impl<U: Message + Default> Decoder for WireDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let message = buf.copy_to_bytes(buf.remaining());
        U::decode(message)
            .map(Some)
            .map_err(|err| not_a_valid::<U>(&err.to_string()))
    }
}

/// `the message is not a valid apprentice.v1.CreateRunRequest: …`, prost's reason clipped.
fn not_a_valid<U>(reason: &str) -> Status {
    let name = std::any::type_name::<U>()
        .rsplit("::")
        .next()
        .unwrap_or("message");
    let reason = match reason.char_indices().nth(MAX_DETAIL_CHARS) {
        Some((at, _)) => format!("{}…", &reason[..at]),
        None => reason.to_string(),
    };
    Status::invalid_argument(format!(
        "the message is not a valid apprentice.v1.{name}: {reason}"
    ))
}

/// A status from reading a message, with tonic's OUT_OF_RANGE for a message over the size
/// limit reported as RESOURCE_EXHAUSTED; any other status as it is. Neither the codec nor
/// the handlers report OUT_OF_RANGE, so on a received message it is always the limit.
pub fn over_limit(status: Status) -> Status {
    if status.code() == Code::OutOfRange {
        Status::resource_exhausted(status.message())
    } else {
        status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_decode_failure_names_the_message_and_clips_the_reason() {
        let err = crate::proto::CreateRunRequest::decode(&[0x0a, 0x05, 0x01][..])
            .expect_err("a truncated message");
        let status = not_a_valid::<crate::proto::CreateRunRequest>(&err.to_string());
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(
            status
                .message()
                .starts_with("the message is not a valid apprentice.v1.CreateRunRequest: "),
            "{}",
            status.message()
        );
        let status = not_a_valid::<crate::proto::StepBatch>(&"é".repeat(10_000));
        assert!(status.message().contains("apprentice.v1.StepBatch: éé"));
        assert!(status.message().ends_with('…'));
        assert!(status.message().chars().count() < MAX_DETAIL_CHARS + 80);
    }

    #[test]
    fn only_the_size_limit_becomes_resource_exhausted() {
        let limit = over_limit(Status::out_of_range("decoded message length too large"));
        assert_eq!(limit.code(), Code::ResourceExhausted);
        assert_eq!(limit.message(), "decoded message length too large");
        assert_eq!(
            over_limit(Status::invalid_argument("x")).code(),
            Code::InvalidArgument
        );
    }
}
