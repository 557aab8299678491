//! Marker dictionaries: bit codes loaded from the JSON file of OpenCV's predefined dictionaries.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use super::MarkerError;

/// The dictionaries file shipped with the crate (DICT_4X4_50, DICT_5X5_250, DICT_6X6_250,
/// DICT_APRILTAG_36h11), embedded so that callers need no file at run time.
pub const BUILTIN_DICTIONARIES_JSON: &str = include_str!("../../tests/data/aruco/dictionaries.json");

#[derive(Deserialize)]
struct DictionaryFile {
    dictionaries: BTreeMap<String, DictionaryEntry>,
}

#[derive(Deserialize)]
struct DictionaryEntry {
    marker_size: usize,
    max_correction_bits: usize,
    codes: Vec<String>,
}

/// One marker dictionary: `marker_size` x `marker_size` data bits per marker (black border of one
/// cell excluded), codes row-major from the top-left cell, 1 = white.
#[derive(Clone, Debug, PartialEq)]
pub struct Dictionary {
    pub name: String,
    pub marker_size: usize,
    /// How many wrong bits the dictionary can correct (half its minimum Hamming distance, less one).
    pub max_correction_bits: usize,
    /// Codes as bit masks: bit `r * marker_size + c` is the cell in row r, column c.
    codes: Vec<u64>,
    /// For each code its four rotations (index k: the code as read with the corners shifted by k).
    rotations: Vec<[u64; 4]>,
}

impl Dictionary {
    /// Builds a dictionary from codes given as bit masks (bit `r * n + c` = cell r, c; 1 = white).
    pub fn from_codes(
        name: &str,
        marker_size: usize,
        max_correction_bits: usize,
        codes: Vec<u64>,
    ) -> Result<Self, MarkerError> {
        if !(2..=8).contains(&marker_size) {
            return Err(MarkerError::BadDictionary {
                field: format!("{name}.marker_size"),
                message: format!("{marker_size} is not in 2..=8"),
            });
        }
        if max_correction_bits > marker_size * marker_size / 2 {
            return Err(MarkerError::BadDictionary {
                field: format!("{name}.max_correction_bits"),
                message: format!(
                    "{max_correction_bits} is more than half of the {} bits",
                    marker_size * marker_size
                ),
            });
        }
        if codes.is_empty() {
            return Err(MarkerError::BadDictionary {
                field: format!("{name}.codes"),
                message: "no codes".into(),
            });
        }
        let nbits = marker_size * marker_size;
        if let Some((i, _)) = codes.iter().enumerate().find(|(_, c)| nbits < 64 && **c >> nbits != 0) {
            return Err(MarkerError::BadDictionary {
                field: format!("{name}.codes[{i}]"),
                message: format!("more than {nbits} bits"),
            });
        }
        let rotations = codes
            .iter()
            .map(|&c| {
                let mut r = [c; 4];
                for k in 1..4 {
                    r[k] = rotate_bits(r[k - 1], marker_size);
                }
                r
            })
            .collect();
        Ok(Dictionary {
            name: name.to_string(),
            marker_size,
            max_correction_bits,
            codes,
            rotations,
        })
    }

    /// Loads dictionary `name` from the text of a dictionaries JSON file.
    pub fn from_json(json: &str, name: &str) -> Result<Self, MarkerError> {
        let file: DictionaryFile = serde_json::from_str(json)?;
        let known = file.dictionaries.keys().cloned().collect::<Vec<_>>().join(", ");
        let Some(entry) = file.dictionaries.get(name) else {
            return Err(MarkerError::UnknownDictionary {
                name: name.to_string(),
                known,
            });
        };
        let n = entry.marker_size;
        let mut codes = Vec::with_capacity(entry.codes.len());
        for (i, s) in entry.codes.iter().enumerate() {
            if s.len() != n * n || !s.bytes().all(|b| b == b'0' || b == b'1') {
                return Err(MarkerError::BadDictionary {
                    field: format!("{name}.codes[{i}]"),
                    message: format!("{s:?} is not a string of {} bits", n * n),
                });
            }
            let code = s
                .bytes()
                .enumerate()
                .fold(0u64, |acc, (k, b)| acc | (u64::from(b == b'1') << k));
            codes.push(code);
        }
        Dictionary::from_codes(name, n, entry.max_correction_bits, codes)
    }

    /// Loads dictionary `name` from a dictionaries JSON file.
    pub fn from_json_file(path: &Path, name: &str) -> Result<Self, MarkerError> {
        let text = std::fs::read_to_string(path).map_err(|source| MarkerError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Dictionary::from_json(&text, name)
    }

    /// One of the built-in dictionaries by its OpenCV name, e.g. `"DICT_6X6_250"`.
    pub fn builtin(name: &str) -> Result<Self, MarkerError> {
        Dictionary::from_json(BUILTIN_DICTIONARIES_JSON, name)
    }

    /// The names of the dictionaries in a dictionaries JSON text.
    pub fn names_in(json: &str) -> Result<Vec<String>, MarkerError> {
        let file: DictionaryFile = serde_json::from_str(json)?;
        Ok(file.dictionaries.keys().cloned().collect())
    }

    /// Number of markers.
    pub fn len(&self) -> usize {
        self.codes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.codes.is_empty()
    }

    /// The code of marker `id` (bit `r * n + c` = cell r, c; 1 = white).
    pub fn code(&self, id: usize) -> Result<u64, MarkerError> {
        self.codes.get(id).copied().ok_or(MarkerError::UnknownId {
            id,
            dictionary: self.name.clone(),
            count: self.codes.len(),
        })
    }

    /// The cell bits of marker `id` as rows (true = white), border excluded.
    pub fn bits(&self, id: usize) -> Result<Vec<Vec<bool>>, MarkerError> {
        let code = self.code(id)?;
        let n = self.marker_size;
        Ok((0..n)
            .map(|r| (0..n).map(|c| code >> (r * n + c) & 1 == 1).collect())
            .collect())
    }

    /// The best match of bits read with the candidate corners in their given order:
    /// `(id, rotation, hamming distance)`, where `rotation` k means the marker's top-left
    /// corner is the candidate's corner k.
    pub fn identify(&self, read: u64) -> (usize, usize, u32) {
        let mut best = (0, 0, u32::MAX);
        for (id, rots) in self.rotations.iter().enumerate() {
            for (k, &r) in rots.iter().enumerate() {
                let d = (r ^ read).count_ones();
                if d < best.2 {
                    best = (id, k, d);
                }
            }
        }
        best
    }
}

/// A code turned by a quarter: the bits one reads when the candidate's corners are taken one
/// further along (its corner 1 as the top-left), `new(r, c) = old(n - 1 - c, r)`. So a reading
/// equal to the code turned k times means the marker's top-left corner is the candidate's
/// corner k, which is how `Dictionary::identify` reports the rotation.
pub(crate) fn rotate_bits(code: u64, n: usize) -> u64 {
    let mut out = 0u64;
    for r in 0..n {
        for c in 0..n {
            if code >> (r * n + c) & 1 == 1 {
                // cell (r, c) of the input goes to (c, n - 1 - r)
                let (r2, c2) = (c, n - 1 - r);
                out |= 1 << (r2 * n + c2);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_quarter_turns_are_the_identity_and_identify_reports_them() {
        let dict = Dictionary::builtin("DICT_5X5_250").unwrap();
        let code = dict.code(17).unwrap();
        let mut r = code;
        for k in 1..4 {
            r = rotate_bits(r, 5);
            assert_eq!(dict.identify(r), (17, k, 0));
        }
        assert_eq!(rotate_bits(r, 5), code);
        // Cell (0, 0) (top-left) goes to (0, n - 1) (top-right) in one turn.
        assert_eq!(rotate_bits(1, 5), 1 << 4);
    }
}
