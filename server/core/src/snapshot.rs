//! The envelope of state snapshots (a room's pipeline, its map builder): what
//! a snapshot's bytes are and how a reader refuses the ones it cannot read.
//!
//! Layout: a 4-byte magic naming what is inside, the format version as a
//! little-endian `u16`, then the state in postcard (fixed-width little-endian
//! floats, so every `f64` and `f32`, NaN payloads included, comes back bit for
//! bit). postcard is not self-describing: bytes of another layout would decode
//! into garbage rather than fail, so the version is checked before anything
//! else, and each state type bumps its version whenever its layout changes.
//! Hash maps are written sorted by key, so equal states give equal bytes.

use serde::Serialize;
use serde::de::DeserializeOwned;

/// Why a snapshot could not be restored. Restoring never panics and never
/// returns a state built from bytes it does not understand.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum SnapshotError {
    /// Shorter than the header, or another kind of snapshot (wrong magic).
    #[error("not a {expected} snapshot")]
    NotASnapshot {
        /// The kind the reader expected.
        expected: &'static str,
    },
    /// Written in a format version this build does not read (an older build's).
    #[error("{kind} snapshot format version {found}; this build reads version {supported}")]
    Version {
        /// The kind of snapshot.
        kind: &'static str,
        /// The version in the bytes.
        found: u16,
        /// The only version this build reads.
        supported: u16,
    },
    /// The right header but a body that does not decode (truncated or corrupt).
    #[error("{kind} snapshot body is corrupt: {detail}")]
    Corrupt {
        /// The kind of snapshot.
        kind: &'static str,
        /// What the decoder said.
        detail: String,
    },
    /// The snapshot was taken with other settings or other sensors than the
    /// ones given to restore it: continuing it would mix two configurations.
    #[error("{kind} snapshot was taken with other {what}")]
    Mismatch {
        /// The kind of snapshot.
        kind: &'static str,
        /// What differs (`settings`, `sensors`).
        what: &'static str,
    },
}

/// What a snapshot holds, its magic and its current format version. Public so
/// that the service can put its own per-room bookkeeping in the same envelope.
#[derive(Clone, Copy, Debug)]
pub struct Kind {
    /// Human name, for errors.
    pub name: &'static str,
    /// The first four bytes.
    pub magic: [u8; 4],
    /// The format version this build writes and reads.
    pub version: u16,
}

const HEADER_BYTES: usize = 6;

/// The snapshot bytes of `state`.
pub fn encode<T: Serialize>(kind: Kind, state: &T) -> Vec<u8> {
    let mut out = Vec::with_capacity(4096);
    out.extend_from_slice(&kind.magic);
    out.extend_from_slice(&kind.version.to_le_bytes());
    // Writing into a Vec fails only for types serde cannot express, none of
    // which are in the states; such a bug shows as an empty body that no
    // restore accepts, never as a panic in the service.
    match postcard::to_extend(state, out) {
        Ok(out) => out,
        Err(_) => {
            let mut header = kind.magic.to_vec();
            header.extend_from_slice(&kind.version.to_le_bytes());
            header
        }
    }
}

/// The state in `bytes`, after checking that they are a `kind` snapshot of its current version.
pub fn decode<T: DeserializeOwned>(kind: Kind, bytes: &[u8]) -> Result<T, SnapshotError> {
    if bytes.len() < HEADER_BYTES || bytes[..4] != kind.magic {
        return Err(SnapshotError::NotASnapshot {
            expected: kind.name,
        });
    }
    let found = u16::from_le_bytes([bytes[4], bytes[5]]);
    if found != kind.version {
        return Err(SnapshotError::Version {
            kind: kind.name,
            found,
            supported: kind.version,
        });
    }
    let corrupt = |detail: String| SnapshotError::Corrupt {
        kind: kind.name,
        detail,
    };
    let (state, rest) =
        postcard::take_from_bytes(&bytes[HEADER_BYTES..]).map_err(|e| corrupt(e.to_string()))?;
    if !rest.is_empty() {
        return Err(corrupt(format!("{} bytes after the state", rest.len())));
    }
    Ok(state)
}

/// Serde for hash maps keyed by grid cells, written as a list sorted by key
/// (a hash map's iteration order depends on its history, the bytes must not).
pub(crate) mod sorted_map {
    use std::collections::HashMap;
    use std::hash::{BuildHasher, Hash};

    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<K, V, H, S>(map: &HashMap<K, V, H>, serializer: S) -> Result<S::Ok, S::Error>
    where
        K: Serialize + Ord,
        V: Serialize,
        S: Serializer,
    {
        let mut entries: Vec<(&K, &V)> = map.iter().collect();
        entries.sort_unstable_by(|a, b| a.0.cmp(b.0));
        entries.serialize(serializer)
    }

    pub fn deserialize<'de, K, V, H, D>(deserializer: D) -> Result<HashMap<K, V, H>, D::Error>
    where
        K: Deserialize<'de> + Eq + Hash,
        V: Deserialize<'de>,
        H: BuildHasher + Default,
        D: Deserializer<'de>,
    {
        let entries = Vec::<(K, V)>::deserialize(deserializer)?;
        let mut map = HashMap::with_capacity_and_hasher(entries.len(), H::default());
        map.extend(entries);
        Ok(map)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const KIND: Kind = Kind {
        name: "test",
        magic: *b"LSTT",
        version: 3,
    };

    #[test]
    fn floats_come_back_bit_for_bit_and_other_versions_are_refused() {
        let state = (
            vec![
                f64::NAN,
                -0.0,
                f64::INFINITY,
                1.0e-310,
                f64::from_bits(0x7ff8_dead_beef_0001),
            ],
            vec![f32::from_bits(0xffc0_1234), -f32::INFINITY],
        );
        let bytes = encode(KIND, &state);
        let back: (Vec<f64>, Vec<f32>) = decode(KIND, &bytes).unwrap();
        let bits = |s: &(Vec<f64>, Vec<f32>)| {
            (
                s.0.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                s.1.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            )
        };
        assert_eq!(bits(&back), bits(&state));

        let mut older = bytes.clone();
        older[4] = 2;
        assert_eq!(
            decode::<(Vec<f64>, Vec<f32>)>(KIND, &older),
            Err(SnapshotError::Version {
                kind: "test",
                found: 2,
                supported: 3
            })
        );
        let other = Kind {
            magic: *b"LSXX",
            ..KIND
        };
        assert!(matches!(
            decode::<(Vec<f64>, Vec<f32>)>(other, &bytes),
            Err(SnapshotError::NotASnapshot { .. })
        ));
        assert!(matches!(
            decode::<(Vec<f64>, Vec<f32>)>(KIND, &bytes[..3]),
            Err(SnapshotError::NotASnapshot { .. })
        ));
        // Truncated or padded bodies are corrupt, never a shorter state.
        for cut in HEADER_BYTES..bytes.len() {
            assert!(matches!(
                decode::<(Vec<f64>, Vec<f32>)>(KIND, &bytes[..cut]),
                Err(SnapshotError::Corrupt { .. })
            ));
        }
        let mut padded = bytes;
        padded.push(0);
        assert!(matches!(
            decode::<(Vec<f64>, Vec<f32>)>(KIND, &padded),
            Err(SnapshotError::Corrupt { .. })
        ));
    }
}
