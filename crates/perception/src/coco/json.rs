//! Reading COCO JSON field by field, so that every error names the item and field at fault, and
//! writing files atomically.

use std::borrow::Cow;
use std::path::Path;

use serde_json::{Map, Value};

use super::rle::Rle;
use super::{Keypoint, Segmentation};
use crate::error::{PerceptionError, Result};

/// Marks a bare `NaN`/`Infinity` token (which Python's `json.dump` writes but JSON forbids) so
/// that it reaches validation, which can say which field holds it.
const NON_FINITE: &str = "\u{0}non-finite:";

/// Quotes bare `NaN`, `Infinity` and `-Infinity` tokens outside strings.
fn quote_non_finite(text: &str) -> Cow<'_, str> {
    let bytes = text.as_bytes();
    let mut out: Option<String> = None;
    let mut in_string = false;
    let mut escaped = false;
    let mut copied = 0;
    let mut i = 0;
    while i < bytes.len() {
        let b = bytes[i];
        if in_string {
            if escaped {
                escaped = false;
            } else if b == b'\\' {
                escaped = true;
            } else if b == b'"' {
                in_string = false;
            }
            i += 1;
            continue;
        }
        if b == b'"' {
            in_string = true;
            i += 1;
            continue;
        }
        let token = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| bytes[i..].starts_with(t.as_bytes()));
        if let Some(token) = token {
            let o = out.get_or_insert_with(|| String::with_capacity(text.len() + 32));
            o.push_str(&text[copied..i]);
            o.push('"');
            o.push_str(&NON_FINITE.replace('\u{0}', "\\u0000"));
            o.push_str(token);
            o.push('"');
            i += token.len();
            copied = i;
            continue;
        }
        i += 1;
    }
    match out {
        Some(mut o) => {
            o.push_str(&text[copied..]);
            Cow::Owned(o)
        }
        None => Cow::Borrowed(text),
    }
}

/// Parses JSON text; `origin` (a path or a label) goes into the error.
pub(crate) fn parse_json(text: &str, origin: &str) -> Result<Value> {
    serde_json::from_str(&quote_non_finite(text)).map_err(|source| PerceptionError::Json {
        origin: origin.to_string(),
        source,
    })
}

/// Reads a whole file as text.
pub(crate) fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| PerceptionError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn kind(v: &Value) -> String {
    match v {
        Value::Null => "null".into(),
        Value::Bool(_) => "a boolean".into(),
        Value::Number(_) => "a number".into(),
        Value::String(s) => match s.strip_prefix(NON_FINITE) {
            Some(token) => format!("non-finite number {token}"),
            None => "a string".into(),
        },
        Value::Array(a) => format!("a list of {}", a.len()),
        Value::Object(_) => "an object".into(),
    }
}

/// A finite number, or a message saying what the value is instead.
fn as_number(v: &Value) -> std::result::Result<f64, String> {
    match v {
        Value::Number(n) => n
            .as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("number {n} is not a finite 64-bit float")),
        Value::String(s) if s.starts_with(NON_FINITE) => Err(kind(v)),
        other => Err(format!("expected a number, got {}", kind(other))),
    }
}

/// One JSON object being read as a named COCO item (`annotation 17`, `image 3`, ...).
pub(crate) struct Item<'a> {
    pub name: String,
    obj: &'a Map<String, Value>,
}

impl<'a> Item<'a> {
    /// `name` is how errors call the item (`annotations[4]` until its id is known).
    pub fn new(value: &'a Value, name: String) -> Result<Self> {
        match value {
            Value::Object(obj) => Ok(Self { name, obj }),
            other => Err(PerceptionError::InvalidField {
                item: name,
                field: String::new(),
                problem: format!("expected an object, got {}", kind(other)),
            }),
        }
    }

    /// Renames the item once its id is known.
    pub fn rename(&mut self, name: String) {
        self.name = name;
    }

    pub fn err(&self, field: &str, problem: impl Into<String>) -> PerceptionError {
        PerceptionError::InvalidField {
            item: self.name.clone(),
            field: field.to_string(),
            problem: problem.into(),
        }
    }

    /// A field that is present and not `null`.
    pub fn get(&self, field: &str) -> Option<&'a Value> {
        self.obj.get(field).filter(|v| !v.is_null())
    }

    pub fn required(&self, field: &str) -> Result<&'a Value> {
        self.get(field).ok_or_else(|| self.err(field, "missing"))
    }

    pub fn number(&self, field: &str) -> Result<f64> {
        as_number(self.required(field)?).map_err(|p| self.err(field, p))
    }

    pub fn optional_number(&self, field: &str) -> Result<Option<f64>> {
        self.get(field)
            .map(|v| as_number(v).map_err(|p| self.err(field, p)))
            .transpose()
    }

    /// An integer id (integral floats such as `3.0` are accepted, as Python writes them).
    pub fn id(&self, field: &str) -> Result<i64> {
        let v = self.required(field)?;
        if let Some(i) = v.as_i64() {
            return Ok(i);
        }
        let x = as_number(v).map_err(|p| self.err(field, p))?;
        if x.fract() == 0.0 && x.abs() < 9.0e15 {
            Ok(x as i64)
        } else {
            Err(self.err(field, format!("expected an integer id, got {x}")))
        }
    }

    pub fn dimension(&self, field: &str) -> Result<u32> {
        let x = self.number(field)?;
        if x.fract() == 0.0 && x >= 1.0 && x <= u32::MAX as f64 {
            Ok(x as u32)
        } else {
            Err(self.err(field, format!("expected a positive integer, got {x}")))
        }
    }

    pub fn string(&self, field: &str) -> Result<String> {
        match self.required(field)? {
            Value::String(s) if !s.starts_with(NON_FINITE) => Ok(s.clone()),
            other => Err(self.err(field, format!("expected a string, got {}", kind(other)))),
        }
    }

    pub fn optional_string(&self, field: &str) -> Result<Option<String>> {
        if self.get(field).is_none() {
            return Ok(None);
        }
        self.string(field).map(Some)
    }

    /// A list of finite numbers.
    pub fn numbers_in(&self, field: &str, v: &Value) -> Result<Vec<f64>> {
        let Value::Array(items) = v else {
            return Err(self.err(field, format!("expected a list of numbers, got {}", kind(v))));
        };
        items
            .iter()
            .enumerate()
            .map(|(i, x)| as_number(x).map_err(|p| self.err(field, format!("element {i}: {p}"))))
            .collect()
    }

    pub fn optional_bool_flag(&self, field: &str) -> Result<bool> {
        match self.get(field) {
            None => Ok(false),
            Some(Value::Bool(b)) => Ok(*b),
            Some(v) => {
                let x = as_number(v).map_err(|p| self.err(field, p))?;
                if x == 0.0 || x == 1.0 {
                    Ok(x == 1.0)
                } else {
                    Err(self.err(field, format!("expected 0 or 1, got {x}")))
                }
            }
        }
    }

    pub fn bbox(&self) -> Result<Option<[f64; 4]>> {
        let Some(v) = self.get("bbox") else {
            return Ok(None);
        };
        let n = self.numbers_in("bbox", v)?;
        let b: [f64; 4] = n
            .as_slice()
            .try_into()
            .map_err(|_| self.err("bbox", format!("expected 4 numbers, got {}", n.len())))?;
        Ok(Some(b))
    }

    pub fn keypoints(&self) -> Result<Option<Vec<Keypoint>>> {
        let Some(v) = self.get("keypoints") else {
            return Ok(None);
        };
        let n = self.numbers_in("keypoints", v)?;
        if n.len() % 3 != 0 {
            return Err(self.err(
                "keypoints",
                format!("expected x, y, v triples, got {} numbers", n.len()),
            ));
        }
        Ok(Some(
            n.chunks_exact(3)
                .map(|c| Keypoint {
                    x: c[0],
                    y: c[1],
                    v: c[2],
                })
                .collect(),
        ))
    }

    pub fn segmentation(&self) -> Result<Option<Segmentation>> {
        const F: &str = "segmentation";
        let Some(v) = self.get(F) else {
            return Ok(None);
        };
        match v {
            Value::Array(parts) => {
                let polygons = parts
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        self.numbers_in(F, p)
                            .map_err(|e| self.err(F, format!("polygon {i}: {}", problem_of(e))))
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(Some(Segmentation::Polygons(polygons)))
            }
            Value::Object(obj) => {
                let size = obj.get("size").ok_or_else(|| self.err(F, "RLE without \"size\""))?;
                let size = self
                    .numbers_in(F, size)
                    .map_err(|e| self.err(F, format!("\"size\": {}", problem_of(e))))?;
                let [h, w] = size.as_slice() else {
                    return Err(self.err(
                        F,
                        format!("\"size\": expected [height, width], got {} numbers", size.len()),
                    ));
                };
                if h.fract() != 0.0
                    || w.fract() != 0.0
                    || *h < 1.0
                    || *w < 1.0
                    || *h > u32::MAX as f64
                    || *w > u32::MAX as f64
                {
                    return Err(self.err(F, format!("\"size\": expected positive integers, got [{h}, {w}]")));
                }
                let (h, w) = (*h as u32, *w as u32);
                let bad = |e: PerceptionError| self.err(F, problem_of(e));
                match obj.get("counts") {
                    Some(Value::String(s)) => Ok(Some(Segmentation::Rle {
                        rle: Rle::from_compressed(h, w, s).map_err(bad)?,
                        compressed: true,
                    })),
                    Some(Value::Array(items)) => {
                        let counts = items
                            .iter()
                            .enumerate()
                            .map(|(i, c)| match c.as_u64().and_then(|c| u32::try_from(c).ok()) {
                                Some(c) => Ok(c),
                                None => Err(self.err(
                                    F,
                                    format!(
                                        "\"counts\" element {i}: expected a non-negative integer, got {}",
                                        kind(c)
                                    ),
                                )),
                            })
                            .collect::<Result<Vec<u32>>>()?;
                        Ok(Some(Segmentation::Rle {
                            rle: Rle::new(h, w, counts).map_err(bad)?,
                            compressed: false,
                        }))
                    }
                    Some(other) => Err(self.err(
                        F,
                        format!("\"counts\": expected a string or a list, got {}", kind(other)),
                    )),
                    None => Err(self.err(F, "RLE without \"counts\"")),
                }
            }
            other => Err(self.err(F, format!("expected polygons or an RLE object, got {}", kind(other)))),
        }
    }
}

/// The message of an error without its item/field prefix, for nesting.
fn problem_of(e: PerceptionError) -> String {
    match e {
        PerceptionError::InvalidField { problem, .. } => problem,
        PerceptionError::InvalidRle(p) => p,
        other => other.to_string(),
    }
}

/// The JSON form of a segmentation.
pub(crate) fn segmentation_to_json(s: &Segmentation) -> Value {
    match s {
        Segmentation::Polygons(p) => Value::from(p.clone()),
        Segmentation::Rle { rle, compressed } => {
            let counts = if *compressed {
                Value::from(rle.to_compressed())
            } else {
                Value::from(rle.counts.clone())
            };
            serde_json::json!({ "size": [rle.height, rle.width], "counts": counts })
        }
    }
}

pub(crate) fn keypoints_to_json(k: &[Keypoint]) -> Value {
    Value::from(k.iter().flat_map(|k| [k.x, k.y, k.v]).collect::<Vec<f64>>())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bare_non_finite_tokens_are_quoted_outside_strings_only() {
        let t = r#"{"a": NaN, "b": "NaN \" Infinity", "c": [-Infinity, 1]}"#;
        let v = parse_json(t, "test").unwrap();
        assert_eq!(as_number(&v["a"]).unwrap_err(), "non-finite number NaN");
        assert_eq!(v["b"], "NaN \" Infinity");
        assert_eq!(as_number(&v["c"][0]).unwrap_err(), "non-finite number -Infinity");
    }
}
