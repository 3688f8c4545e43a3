//! Rows in PostgreSQL's binary `COPY` format, for `COPY … FROM STDIN (FORMAT binary)`: the
//! fastest way into a table (the server parses no text and plans no statement per row).
//!
//! The format (PostgreSQL's documentation, "COPY", "Binary Format"): an 11-byte signature,
//! a 32-bit flags field and a 32-bit header extension length; then each row as a 16-bit field
//! count and each field as a 32-bit length (−1 for NULL) and its bytes in the type's binary
//! send format (network byte order: `bigint` 8 bytes, `double precision` an IEEE 754 double,
//! `boolean` one byte, `bytea` its bytes as they are); then a 16-bit −1.

/// The signature every binary `COPY` stream opens with.
const SIGNATURE: &[u8; 11] = b"PGCOPY\n\xff\r\n\0";

/// A binary `COPY` stream being written, row by row.
pub(super) struct BinaryRows {
    buf: Vec<u8>,
    /// Fields each row has (the `COPY` statement's column list).
    fields: u16,
    /// Fields written of the row under way.
    written: u16,
}

impl BinaryRows {
    /// A stream of rows of `fields` columns; `capacity` bytes reserved up front.
    pub(super) fn new(fields: u16, capacity: usize) -> Self {
        let mut buf = Vec::with_capacity(capacity + 19);
        buf.extend_from_slice(SIGNATURE);
        buf.extend_from_slice(&0i32.to_be_bytes()); // flags: no OIDs
        buf.extend_from_slice(&0i32.to_be_bytes()); // no header extension
        BinaryRows {
            buf,
            fields,
            written: fields,
        }
    }

    /// Starts the next row (the one before must have all its fields).
    pub(super) fn row(&mut self) {
        debug_assert_eq!(self.written, self.fields, "a row is missing fields");
        self.buf
            .extend_from_slice(&(self.fields as i16).to_be_bytes());
        self.written = 0;
    }

    fn field(&mut self, bytes: &[u8]) {
        self.buf
            .extend_from_slice(&(bytes.len() as i32).to_be_bytes());
        self.buf.extend_from_slice(bytes);
        self.written += 1;
    }

    pub(super) fn bigint(&mut self, v: i64) {
        self.field(&v.to_be_bytes());
    }

    pub(super) fn double(&mut self, v: f64) {
        self.field(&v.to_bits().to_be_bytes());
    }

    pub(super) fn boolean(&mut self, v: bool) {
        self.field(&[u8::from(v)]);
    }

    pub(super) fn bytea(&mut self, v: &[u8]) {
        self.field(v);
    }

    pub(super) fn null(&mut self) {
        self.buf.extend_from_slice(&(-1i32).to_be_bytes());
        self.written += 1;
    }

    pub(super) fn bytea_or_null(&mut self, v: Option<&[u8]>) {
        match v {
            Some(v) => self.bytea(v),
            None => self.null(),
        }
    }

    /// The whole stream, its trailer written.
    pub(super) fn finish(mut self) -> Vec<u8> {
        debug_assert_eq!(self.written, self.fields, "the last row is missing fields");
        self.buf.extend_from_slice(&(-1i16).to_be_bytes());
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_is_laid_out_as_postgresql_reads_binary_copy() {
        let mut rows = BinaryRows::new(4, 0);
        rows.row();
        rows.bigint(258);
        rows.boolean(true);
        rows.null();
        rows.bytea(b"ab");
        let bytes = rows.finish();
        let mut expected = b"PGCOPY\n\xff\r\n\0".to_vec();
        expected.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0, 0]);
        expected.extend_from_slice(&[0, 4]);
        expected.extend_from_slice(&[0, 0, 0, 8, 0, 0, 0, 0, 0, 0, 1, 2]);
        expected.extend_from_slice(&[0, 0, 0, 1, 1]);
        expected.extend_from_slice(&[0xff, 0xff, 0xff, 0xff]);
        expected.extend_from_slice(&[0, 0, 0, 2, b'a', b'b']);
        expected.extend_from_slice(&[0xff, 0xff]);
        assert_eq!(bytes, expected);
    }
}
