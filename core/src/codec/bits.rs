//! Bit-level and varint primitives shared by the codecs. Readers never panic:
//! running out of input is a [`CodecError::Truncated`].

use super::CodecError;

/// Appends `v` as an unsigned LEB128 varint.
pub fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    loop {
        let byte = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            out.push(byte);
            return;
        }
        out.push(byte | 0x80);
    }
}

/// Reads an unsigned LEB128 varint at `*pos`, advancing it.
///
/// # Errors
/// Truncated input, or more than 10 bytes / a value above u64.
pub fn get_varint(bytes: &[u8], pos: &mut usize, what: &'static str) -> Result<u64, CodecError> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let Some(&b) = bytes.get(*pos) else {
            return Err(CodecError::Truncated { offset: *pos, what });
        };
        *pos += 1;
        let part = u64::from(b & 0x7f);
        if shift == 63 && part > 1 {
            return Err(CodecError::Malformed {
                offset: *pos - 1,
                detail: format!("{what}: varint overflows 64 bits"),
            });
        }
        v |= part << shift;
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(CodecError::Malformed { offset: *pos, detail: format!("{what}: varint longer than 10 bytes") })
}

/// Zigzag: small magnitudes of either sign become small unsigned numbers.
pub fn zigzag(v: i64) -> u64 {
    ((v << 1) ^ (v >> 63)) as u64
}

/// Inverse of [`zigzag`].
pub fn unzigzag(v: u64) -> i64 {
    ((v >> 1) as i64) ^ -((v & 1) as i64)
}

/// MSB-first bit writer.
#[derive(Default)]
pub struct BitWriter {
    bytes: Vec<u8>,
    acc: u64,
    nbits: u32,
}

impl BitWriter {
    /// Writes the low `n` (≤ 57) bits of `v`.
    pub fn put(&mut self, v: u64, n: u32) {
        debug_assert!(n <= 57 && (n == 64 || v >> n == 0));
        self.acc = (self.acc << n) | v;
        self.nbits += n;
        while self.nbits >= 8 {
            self.nbits -= 8;
            self.bytes.push((self.acc >> self.nbits) as u8);
        }
        self.acc &= (1u64 << self.nbits) - 1;
    }

    /// Exp-Golomb code of order `k` (Teuhola 1978): robust to the occasional
    /// large value, unlike Rice codes whose unary part grows linearly.
    pub fn put_exp_golomb(&mut self, v: u64, k: u32) {
        let w = (v >> k) + 1;
        let len = 64 - w.leading_zeros(); // bits of w
        self.put(0, len - 1);
        self.put(w, len);
        if k > 0 {
            self.put(v & ((1 << k) - 1), k);
        }
    }

    /// The bytes, the last one zero-padded.
    pub fn finish(mut self) -> Vec<u8> {
        if self.nbits > 0 {
            self.bytes.push((self.acc << (8 - self.nbits)) as u8);
        }
        self.bytes
    }
}

/// Length in bits of [`BitWriter::put_exp_golomb`]'s code.
pub fn exp_golomb_len(v: u64, k: u32) -> u64 {
    let w = (v >> k) + 1;
    let len = u64::from(64 - w.leading_zeros());
    2 * len - 1 + u64::from(k)
}

/// MSB-first bit reader over a byte slice.
pub struct BitReader<'a> {
    bytes: &'a [u8],
    /// Byte offset of `bytes[0]` in the whole message, for error messages.
    base: usize,
    bit: usize,
}

impl<'a> BitReader<'a> {
    /// Reads `bytes`, which start at message offset `base`.
    pub fn new(bytes: &'a [u8], base: usize) -> Self {
        BitReader { bytes, base, bit: 0 }
    }

    /// Bits not yet read.
    pub fn remaining_bits(&self) -> usize {
        self.bytes.len() * 8 - self.bit
    }

    /// Message offset of the byte being read.
    pub fn offset(&self) -> usize {
        self.base + self.bit / 8
    }

    /// Reads `n` (≤ 57) bits.
    ///
    /// # Errors
    /// Truncated input.
    pub fn get(&mut self, n: u32, what: &'static str) -> Result<u64, CodecError> {
        if self.remaining_bits() < n as usize {
            return Err(CodecError::Truncated { offset: self.offset(), what });
        }
        let mut v = 0u64;
        for _ in 0..n {
            let b = (self.bytes[self.bit / 8] >> (7 - self.bit % 8)) & 1;
            v = (v << 1) | u64::from(b);
            self.bit += 1;
        }
        Ok(v)
    }

    /// Reads an Exp-Golomb code of order `k`.
    ///
    /// # Errors
    /// Truncated input or a code of more than 40 leading zeros (no valid
    /// object-set field needs that many).
    pub fn get_exp_golomb(&mut self, k: u32, what: &'static str) -> Result<u64, CodecError> {
        let mut zeros = 0u32;
        while self.get(1, what)? == 0 {
            zeros += 1;
            if zeros > 40 {
                return Err(CodecError::Malformed {
                    offset: self.offset(),
                    detail: format!("{what}: Exp-Golomb prefix too long"),
                });
            }
        }
        let w = (1u64 << zeros) | self.get(zeros, what)?;
        let low = if k > 0 { self.get(k, what)? } else { 0 };
        Ok(((w - 1) << k) | low)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_golomb_round_trips_and_length_matches() {
        for k in [0u32, 1, 3, 9] {
            let values = [0u64, 1, 2, 3, 7, 100, 12345, 1 << 22];
            let mut w = BitWriter::default();
            let mut bits = 0;
            for &v in &values {
                w.put_exp_golomb(v, k);
                bits += exp_golomb_len(v, k);
            }
            let bytes = w.finish();
            assert_eq!(bytes.len() as u64, bits.div_ceil(8));
            let mut r = BitReader::new(&bytes, 0);
            for &v in &values {
                assert_eq!(r.get_exp_golomb(k, "t").unwrap(), v);
            }
        }
    }

    #[test]
    fn varint_and_zigzag_round_trip() {
        for v in [0u64, 1, 127, 128, 300, u64::MAX] {
            let mut out = Vec::new();
            put_varint(&mut out, v);
            assert_eq!(get_varint(&out, &mut 0, "t").unwrap(), v);
        }
        for v in [0i64, -1, 1, -1000, 1000, i64::MIN / 2] {
            assert_eq!(unzigzag(zigzag(v)), v);
        }
        assert!(get_varint(&[0xff; 11], &mut 0, "t").is_err());
        assert!(get_varint(&[0x80], &mut 0, "t").is_err());
    }
}
