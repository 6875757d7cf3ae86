//! The ACUTROL3000's reply frame, on byte slices: what the controller sends back for every message over TCP
//! and serial (TM-8004 §2: "the response includes an error code and a message length").
//!
//! ```text
//! error code   u32, little-endian (TM-8004 §5.1.1: the native format is little-endian); 0 is success
//! length       u32, little-endian: how many bytes of text follow
//! text         `length` bytes of ASCII: the queried values (`;` between chained replies), CR/LF for a
//!              success without data (TM-9389, build 1848), or the text of an error
//! ```
//!
//! Split as in mini-redis: [`check`] says whether a whole frame is at the front of a buffer (and how long
//! it is) without allocating, [`parse`] takes it apart. The simulator encodes with [`encode`], so both
//! ends agree on one definition; the driver's tests feed it hand-written bytes besides.
//!
//! What the sources leave open, and what is therefore accepted: a trailing CR, LF, CR LF or NUL counted in
//! the length or not (the uncounted case is the client's business, [`super::AclClient`]), and `OK`, CR/LF or
//! nothing as the text of a success without data.

/// The header: error code and length.
pub const HEADER_LEN: usize = 8;

/// Longest text accepted: TM-8004 §2 caps a message at 32,768 characters. A longer length is a header
/// that is not one (a stream out of step, or noise), not a reply to wait for.
pub const MAX_TEXT_LEN: usize = 32_768;

/// A frame that cannot be one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("reply header announces {length} bytes of text (error code {code}), more than the {MAX_TEXT_LEN} a reply may hold")]
    TooLong { code: u32, length: u32 },
}

/// One reply, taken apart.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply<'a> {
    pub code: u32,
    /// The text as counted by the length, terminator and all.
    pub raw: &'a [u8],
}

impl Reply<'_> {
    /// The text without its trailing CR, LF or NUL bytes.
    pub fn text(&self) -> &[u8] {
        strip_terminator(self.raw)
    }

    /// Whether the counted text ends in a terminator: where it does not, the controller may send one after
    /// it, uncounted.
    pub fn terminated(&self) -> bool {
        self.raw.last().is_some_and(|&b| is_terminator(b))
    }
}

/// CR, LF or NUL: the bytes that may end a reply's text.
pub fn is_terminator(b: u8) -> bool {
    matches!(b, b'\r' | b'\n' | 0)
}

pub fn strip_terminator(text: &[u8]) -> &[u8] {
    let end = text.iter().rposition(|&b| !is_terminator(b)).map_or(0, |i| i + 1);
    &text[..end]
}

fn header(buf: &[u8]) -> Option<(u32, u32)> {
    let code = u32::from_le_bytes(buf.get(..4)?.try_into().ok()?);
    let length = u32::from_le_bytes(buf.get(4..8)?.try_into().ok()?);
    Some((code, length))
}

/// The length of the whole frame the header at the front of `buf` announces, header included; `None`
/// before the header is in.
pub fn announced_len(buf: &[u8]) -> Option<usize> {
    header(buf).map(|(_, length)| HEADER_LEN + length as usize)
}

/// The length of the whole frame at the front of `buf`, header included; `None` while it is incomplete.
/// An absurd length is an error as soon as the header is in: waiting for it would hang.
pub fn check(buf: &[u8]) -> Result<Option<usize>, FrameError> {
    let Some((code, length)) = header(buf) else {
        return Ok(None);
    };
    if length as usize > MAX_TEXT_LEN {
        return Err(FrameError::TooLong { code, length });
    }
    let total = HEADER_LEN + length as usize;
    Ok((buf.len() >= total).then_some(total))
}

/// Takes apart the frame [`check`] found at the front of `buf`.
///
/// # Panics
/// If `buf` does not start with a whole frame: call [`check`] first.
pub fn parse(buf: &[u8]) -> Reply<'_> {
    let (code, length) = header(buf).expect("parse after check: a whole header");
    Reply {
        code,
        raw: &buf[HEADER_LEN..HEADER_LEN + length as usize],
    }
}

/// A frame as the controller sends it.
pub fn encode(code: u32, text: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_LEN + text.len());
    out.extend_from_slice(&code.to_le_bytes());
    out.extend_from_slice(&(text.len() as u32).to_le_bytes());
    out.extend_from_slice(text);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bytes the public LabVIEW client matches before a 73-character reply (IEAv-EFO/acutrol3000).
    #[test]
    fn reads_the_header_the_labview_client_matches() {
        let text = format!(" {}", "1".repeat(72));
        let mut bytes = vec![0x00, 0x00, 0x00, 0x00, 0x49, 0x00, 0x00, 0x00];
        bytes.extend_from_slice(text.as_bytes());
        assert_eq!(check(&bytes), Ok(Some(8 + 73)));
        let r = parse(&bytes);
        assert_eq!((r.code, r.raw), (0, text.as_bytes()));
        assert_eq!(encode(0, text.as_bytes()), bytes);
    }

    #[test]
    fn incomplete_until_the_last_byte_and_the_rest_is_left() {
        let mut bytes = encode(0x0A0D, b"12.5\r\n");
        let n = bytes.len();
        bytes.extend_from_slice(&encode(0, b"\r\n"));
        for cut in 0..n {
            assert_eq!(check(&bytes[..cut]), Ok(None), "{cut} bytes");
        }
        assert_eq!(check(&bytes), Ok(Some(n)));
        let r = parse(&bytes);
        // An error code whose bytes are CR and LF: nothing here looks for a newline.
        assert_eq!((r.code, r.text(), r.terminated()), (0x0A0D, &b"12.5"[..], true));
        assert_eq!(check(&bytes[n..]), Ok(Some(10)));
    }

    #[test]
    fn an_absurd_length_is_refused_from_the_header_alone() {
        let mut bytes = 7u32.to_le_bytes().to_vec();
        bytes.extend_from_slice(&(MAX_TEXT_LEN as u32 + 1).to_le_bytes());
        assert_eq!(
            check(&bytes),
            Err(FrameError::TooLong {
                code: 7,
                length: MAX_TEXT_LEN as u32 + 1
            })
        );
        assert_eq!(
            check(&encode(0, &vec![b'x'; MAX_TEXT_LEN])),
            Ok(Some(HEADER_LEN + MAX_TEXT_LEN))
        );
    }

    #[test]
    fn every_terminator_variant_gives_the_same_text() {
        for raw in [&b"1.5"[..], b"1.5\r\n", b"1.5\n", b"1.5\r", b"1.5\0", b"1.5\r\n\0"] {
            let f = encode(0, raw);
            assert_eq!(parse(&f).text(), b"1.5", "{raw:?}");
            assert_eq!(parse(&f).terminated(), raw.len() > 3, "{raw:?}");
        }
        for raw in [&b""[..], b"\r\n", b"\0"] {
            assert_eq!(parse(&encode(0, raw)).text(), b"", "{raw:?}");
        }
    }
}
