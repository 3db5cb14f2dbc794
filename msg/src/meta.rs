//! Typed reads of dora metadata parameters (`shape`, `dtype`, `episode`, ...).

use crate::error::MsgError;
use dora_node_api::{MetadataParameters, Parameter};

pub const DTYPE: &str = "dtype";
pub const SHAPE: &str = "shape";
pub const NAME: &str = "name";

/// Reads an integer parameter; `Ok(None)` when absent.
pub fn get_int(params: &MetadataParameters, port: &str, key: &'static str) -> Result<Option<i64>, MsgError> {
    match params.get(key) {
        None => Ok(None),
        Some(Parameter::Integer(v)) => Ok(Some(*v)),
        Some(Parameter::Float(f)) if f.fract() == 0.0 && f.is_finite() => Ok(Some(*f as i64)),
        Some(Parameter::String(s)) => s.trim().parse::<i64>().map(Some).map_err(|_| MsgError::BadMetadata {
            port: port.to_string(),
            key,
            detail: format!("expected an integer, got string {s:?}"),
        }),
        Some(other) => Err(MsgError::BadMetadata {
            port: port.to_string(),
            key,
            detail: format!("expected an integer, got {}", kind(other)),
        }),
    }
}

/// The `episode` and `step` every per-step message carries (both required).
pub fn episode_step(params: &MetadataParameters, port: &str) -> Result<(i64, i64), MsgError> {
    let need = |key: &'static str| -> Result<i64, MsgError> {
        get_int(params, port, key)?.ok_or(MsgError::MissingMetadata {
            port: port.to_string(),
            key,
            hint: "per-step messages carry the sim's episode and step",
        })
    };
    Ok((need("episode")?, need("step")?))
}

/// Reads a string parameter; `Ok(None)` when absent.
pub fn get_str<'a>(params: &'a MetadataParameters, port: &str, key: &'static str) -> Result<Option<&'a str>, MsgError> {
    match params.get(key) {
        None => Ok(None),
        Some(Parameter::String(s)) => Ok(Some(s.as_str())),
        Some(other) => {
            Err(MsgError::BadMetadata { port: port.to_string(), key, detail: format!("expected a string, got {}", kind(other)) })
        }
    }
}

/// Reads a list of non-negative integers (`shape`). Accepts a dora `ListInt`,
/// or a string like `"[10, 4]"` / `"10x4"` for senders that can only send text.
pub fn get_dims(params: &MetadataParameters, port: &str, key: &'static str) -> Result<Option<Vec<usize>>, MsgError> {
    let bad = |detail: String| MsgError::BadMetadata { port: port.to_string(), key, detail };
    let raw: Vec<i64> = match params.get(key) {
        None => return Ok(None),
        Some(Parameter::ListInt(v)) => v.clone(),
        Some(Parameter::Integer(v)) => vec![*v],
        Some(Parameter::ListFloat(v)) => {
            let mut out = Vec::with_capacity(v.len());
            for f in v {
                if f.fract() != 0.0 || !f.is_finite() {
                    return Err(bad(format!("expected integers, got {f}")));
                }
                out.push(*f as i64);
            }
            out
        }
        Some(Parameter::String(s)) => {
            let t = s.trim().trim_start_matches('[').trim_end_matches(']');
            if t.trim().is_empty() {
                Vec::new()
            } else {
                t.split([',', 'x'])
                    .map(|p| p.trim().parse::<i64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| bad(format!("expected a list of integers, got {s:?}")))?
            }
        }
        Some(other) => return Err(bad(format!("expected a list of integers, got {}", kind(other)))),
    };
    raw.into_iter()
        .map(|d| usize::try_from(d).map_err(|_| bad(format!("negative dimension {d}"))))
        .collect::<Result<Vec<_>, _>>()
        .map(Some)
}

pub fn get_strings(params: &MetadataParameters, port: &str, key: &'static str) -> Result<Option<Vec<String>>, MsgError> {
    match params.get(key) {
        None => Ok(None),
        Some(Parameter::ListString(v)) => Ok(Some(v.clone())),
        Some(other) => Err(MsgError::BadMetadata {
            port: port.to_string(),
            key,
            detail: format!("expected a list of strings, got {}", kind(other)),
        }),
    }
}

pub fn get_ints(params: &MetadataParameters, port: &str, key: &'static str) -> Result<Option<Vec<i64>>, MsgError> {
    match params.get(key) {
        None => Ok(None),
        Some(Parameter::ListInt(v)) => Ok(Some(v.clone())),
        Some(other) => Err(MsgError::BadMetadata {
            port: port.to_string(),
            key,
            detail: format!("expected a list of integers, got {}", kind(other)),
        }),
    }
}

fn kind(p: &Parameter) -> &'static str {
    match p {
        Parameter::Bool(_) => "a bool",
        Parameter::Integer(_) => "an integer",
        Parameter::String(_) => "a string",
        Parameter::ListInt(_) => "a list of integers",
        Parameter::Float(_) => "a float",
        Parameter::ListFloat(_) => "a list of floats",
        Parameter::ListString(_) => "a list of strings",
        _ => "another kind of value",
    }
}

/// Copies the keys that identify a sample (`episode`, `step`, `task`, ...) from
/// an incoming message to an outgoing one, so downstream nodes can align streams.
pub fn carry_ids(from: &MetadataParameters, to: &mut MetadataParameters) {
    for key in ["episode", "step", "task", "task_index", "timestamp_ns"] {
        if let Some(v) = from.get(key) {
            to.insert(key.to_string(), v.clone());
        }
    }
}
