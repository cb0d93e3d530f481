//! The byte readers: the input taken a field at a time, every length checked against what is
//! left before anything is allocated.

use super::super::PickleError;
use super::{Machine, R};

impl<'a> Machine<'a> {
    pub(super) fn remaining(&self) -> usize {
        self.input.len().saturating_sub(self.pos)
    }

    pub(super) fn take(&mut self, n: usize, what: &str) -> R<&'a [u8]> {
        let rest = self.remaining();
        if n > rest {
            return Err(PickleError::Truncated {
                offset: self.input.len(),
                expected: if n == 1 {
                    what.to_string()
                } else {
                    format!(
                        "{what} ({n} bytes from byte {}, only {rest} left)",
                        self.pos
                    )
                },
            });
        }
        let s = self.input.get(self.pos..self.pos + n).unwrap_or_default();
        self.pos += n;
        Ok(s)
    }

    /// `n` bytes of a declared length: checked against what is left before anything else.
    pub(super) fn take_declared(&mut self, n: u64, what: &str) -> R<&'a [u8]> {
        match usize::try_from(n) {
            Ok(n) => self.take(n, what),
            Err(_) => Err(PickleError::Truncated {
                offset: self.input.len(),
                expected: format!(
                    "{what} ({n} bytes from byte {}, only {} left)",
                    self.pos,
                    self.remaining()
                ),
            }),
        }
    }

    pub(super) fn array<const N: usize>(&mut self, what: &str) -> R<[u8; N]> {
        let s = self.take(N, what)?;
        Ok(<[u8; N]>::try_from(s).unwrap_or([0; N]))
    }

    pub(super) fn u8(&mut self, what: &str) -> R<u8> {
        Ok(self.array::<1>(what)?[0])
    }
    pub(super) fn u16(&mut self, what: &str) -> R<u16> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    pub(super) fn u32(&mut self, what: &str) -> R<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    pub(super) fn i32(&mut self, what: &str) -> R<i32> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    pub(super) fn u64(&mut self, what: &str) -> R<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    /// A protocol-0 argument: the bytes up to the next newline, which is consumed.
    pub(super) fn line(&mut self, what: &str) -> R<&'a [u8]> {
        let rest = self.input.get(self.pos..).unwrap_or_default();
        match rest.iter().position(|&b| b == b'\n') {
            Some(i) => {
                let s = rest.get(..i).unwrap_or_default();
                self.pos += i + 1;
                Ok(s)
            }
            None => Err(PickleError::Truncated {
                offset: self.input.len(),
                expected: format!(
                    "a newline ending the {what} argument begun at byte {}",
                    self.pos
                ),
            }),
        }
    }

    /// A declared length of a 4-byte signed field (BINSTRING, LONG4).
    pub(super) fn signed_len(&mut self, what: &str) -> R<u64> {
        let n = self.i32(what)?;
        u64::try_from(n).map_err(|_| self.malformed(format!("negative length {n}")))
    }
}
