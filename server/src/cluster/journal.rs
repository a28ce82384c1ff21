//! A write section's journal: its writes, the commit point (`store.rs`).
//!
//! A section that fits in one NATS message (`max_payload`, 1 MiB by default)
//! is one `journal` message holding its writes. A bigger one — ending a
//! long drive on a landmark map writes every keyframe's identity, staged
//! removal and position with its tiles in one section, about 300 bytes a
//! keyframe — is written in parts: each part a message of its own under
//! `journal.{i}` (a valid journal of some of the writes, in order), then
//! the `journal` message naming the parts by stream sequence. That last
//! message is still the commit point: a writer that dies before it leaves
//! parts that nothing names (the section never happened; the next section
//! in parts overwrites them), one that dies after it leaves a journal the
//! next lease holder finishes from the parts. The parts are removed only
//! after the section's records are published, so a node reading the
//! journal's message finds them, or, if it lags so far that they are gone,
//! finds every record after it in the stream.
//!
//! Formats. Writes: `count u32 LE`, then per write `tag u8 · key len u32 LE
//! · key · present u8 · value len u32 LE · value`. Parts: [`PARTS_MARK`]
//! (which a writes decoder of a build before parts refuses: it reads a
//! count no message holds), `parts u32 LE`, a `u64 LE` sequence per part.

use crate::store::{StoreError, Tree, Write};

use super::keys::JOURNAL;

/// The first word of a journal in parts.
const PARTS_MARK: u32 = u32::MAX;

/// Bytes of a part's message left for its subject and protocol framing
/// under `max_payload`.
const HEADROOM: usize = 4096;

/// A decoded `journal` message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Journal {
    /// The section's writes.
    Writes(Vec<Write>),
    /// The stream sequences of its parts, in order.
    Parts(Vec<u64>),
}

/// The bucket key of part `i`.
pub fn part_key(i: usize) -> String {
    format!("{JOURNAL}.{i}")
}

/// The section's writes encoded in messages of at most `max_payload` bytes
/// each (one message when they fit).
///
/// # Errors
/// One write alone is bigger than a message may be.
pub fn split(writes: &[Write], max_payload: usize) -> Result<Vec<Vec<u8>>, StoreError> {
    if 4 + writes.iter().map(encoded_len).sum::<usize>() <= max_payload {
        return Ok(vec![encode(writes)]);
    }
    let room = max_payload.saturating_sub(HEADROOM);
    let (mut parts, mut start, mut bytes) = (Vec::new(), 0, 4);
    for (i, w) in writes.iter().enumerate() {
        let len = encoded_len(w);
        if 4 + len > room {
            return Err(StoreError::Unavailable(format!(
                "map store unavailable for this write: one record of it is {len} bytes, more than NATS's max_payload \
                 ({max_payload}) lets a message hold: raise max_payload"
            )));
        }
        if bytes + len > room {
            parts.push(encode(&writes[start..i]));
            (start, bytes) = (i, 4);
        }
        bytes += len;
    }
    parts.push(encode(&writes[start..]));
    Ok(parts)
}

/// The `journal` message of a section written in parts.
pub fn parts_message(sequences: &[u64]) -> Vec<u8> {
    let mut out = PARTS_MARK.to_le_bytes().to_vec();
    out.extend_from_slice(&(sequences.len() as u32).to_le_bytes());
    for s in sequences {
        out.extend_from_slice(&s.to_le_bytes());
    }
    out
}

/// Parses a `journal` message.
///
/// # Errors
/// A truncated or malformed journal.
pub fn decode(bytes: &[u8]) -> Result<Journal, StoreError> {
    if bytes.get(..4) != Some(&PARTS_MARK.to_le_bytes()[..]) {
        return decode_writes(bytes).map(Journal::Writes);
    }
    let word = bytes.get(4..8).ok_or_else(|| bad("a journal in parts without its count"))?;
    let n = u32::from_le_bytes(word.try_into().expect("4 bytes")) as usize;
    let rest = &bytes[8..];
    if rest.len() != n * 8 {
        return Err(bad("a journal in parts whose sequences do not match its count"));
    }
    Ok(Journal::Parts(rest.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()))
}

/// Parses a message of writes (a whole journal, or a part).
///
/// # Errors
/// A truncated or malformed journal.
pub fn decode_writes(bytes: &[u8]) -> Result<Vec<Write>, StoreError> {
    let mut pos = 0usize;
    let mut take = |len: usize| -> Result<&[u8], StoreError> {
        let s = bytes.get(pos..pos + len).ok_or_else(|| bad("runs past its end"))?;
        pos += len;
        Ok(s)
    };
    let word = |b: &[u8]| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize;
    let n = word(take(4)?);
    let mut writes = Vec::with_capacity(n.min(1 << 16));
    for _ in 0..n {
        let tree = Tree::of_tag(take(1)?[0]).ok_or_else(|| bad("unknown tree"))?;
        let kl = word(take(4)?);
        let key = take(kl)?.to_vec();
        let value = match take(1)?[0] {
            0 => None,
            1 => {
                let vl = word(take(4)?);
                Some(take(vl)?.to_vec())
            }
            _ => return Err(bad("bad presence byte")),
        };
        writes.push(Write { tree, key, value });
    }
    if pos != bytes.len() {
        return Err(bad("bytes after its last write"));
    }
    Ok(writes)
}

fn bad(detail: &str) -> StoreError {
    StoreError::Corrupt { key: JOURNAL.into(), detail: detail.into() }
}

fn encode(writes: &[Write]) -> Vec<u8> {
    let mut out = (writes.len() as u32).to_le_bytes().to_vec();
    for w in writes {
        encode_write(&mut out, w);
    }
    out
}

/// The bytes [`encode_write`] writes for `w`.
fn encoded_len(w: &Write) -> usize {
    1 + 4 + w.key.len() + 1 + w.value.as_ref().map_or(0, |v| 4 + v.len())
}

fn encode_write(out: &mut Vec<u8>, w: &Write) {
    out.push(w.tree.tag());
    out.extend_from_slice(&(w.key.len() as u32).to_le_bytes());
    out.extend_from_slice(&w.key);
    match &w.value {
        Some(v) => {
            out.push(1);
            out.extend_from_slice(&(v.len() as u32).to_le_bytes());
            out.extend_from_slice(v);
        }
        None => out.push(0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn writes(n: usize, value: usize) -> Vec<Write> {
        (0..n)
            .map(|i| match i % 3 {
                0 => Write { tree: Tree::Keyframes, key: vec![i as u8; 17], value: Some(vec![7; value]) },
                1 => Write { tree: Tree::Ids, key: vec![2; 8], value: None },
                _ => Write { tree: Tree::Meta, key: b"map_version".to_vec(), value: Some(vec![]) },
            })
            .collect()
    }

    #[test]
    fn a_journal_that_fits_is_one_message_of_its_writes_and_bad_ones_are_refused() {
        let w = writes(3, 300);
        let j = split(&w, 1 << 20).unwrap();
        assert_eq!(j.len(), 1);
        assert_eq!(decode(&j[0]).unwrap(), Journal::Writes(w));
        for cut in 0..j[0].len() {
            assert!(decode(&j[0][..cut]).is_err(), "a journal cut at {cut} is refused");
        }
        let mut longer = j[0].clone();
        longer.push(0);
        assert!(decode(&longer).is_err());
    }

    #[test]
    fn a_bigger_one_is_split_into_parts_that_fit_and_read_back_in_order() {
        let w = writes(6_000, 200);
        let limit = 64 * 1024;
        let parts = split(&w, limit).unwrap();
        assert!(parts.len() > 5, "{} parts", parts.len());
        assert!(parts.iter().all(|p| p.len() <= limit - HEADROOM));
        assert_eq!(w.iter().map(encoded_len).sum::<usize>() + 4, encode(&w).len());
        let back: Vec<Write> = parts.iter().flat_map(|p| decode_writes(p).unwrap()).collect();
        assert_eq!(back, w);
        let m = parts_message(&[3, 9, 12]);
        assert_eq!(decode(&m).unwrap(), Journal::Parts(vec![3, 9, 12]));
        for cut in 0..m.len() {
            assert!(decode(&m[..cut]).is_err(), "a parts message cut at {cut} is refused");
        }
        // What a build before parts makes of the message: an error, never writes.
        assert!(decode_writes(&m).is_err());
        assert!(split(&writes(1, limit), limit).unwrap_err().to_string().contains("max_payload"));
    }
}
