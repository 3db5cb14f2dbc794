//! Port schemas: what each operator's ports carry, with symbolic dimensions.
//!
//! A schema is written once per operator (in code for Rust operators, as a
//! `schema.yml` beside Python nodes) in this YAML form:
//!
//! ```yaml
//! node: metaworld-sim
//! params:                 # symbolic dims, bound from the node's env in a graph
//!   S: {env: IMAGE_SIZE, default: 128}
//!   K: {}                 # free: unified with the peer
//! inputs:
//!   action_chunk: {dtype: float32, shape: [K, 4], required: false}
//! outputs:
//!   image_corner4: {dtype: uint8, shape: [S, S, 3], encoding: rgb8}
//! ```
//!
//! The same schema is checked on arrival of every message
//! ([`PortSpec::check`]) and before launch by `unimpa graph check`.

use crate::dtype::DType;
use crate::error::MsgError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;

/// One dimension: a number or a symbol bound by the node's config.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    Fixed(usize),
    Sym(String),
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Dim::Fixed(n) => write!(f, "{n}"),
            Dim::Sym(s) => f.write_str(s),
        }
    }
}

fn yes() -> bool {
    true
}
fn is_true(b: &bool) -> bool {
    *b
}
fn is_false(b: &bool) -> bool {
    !*b
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PortSpec {
    pub dtype: DType,
    /// Empty = any shape (text ports, bundles).
    #[serde(default)]
    pub shape: Vec<Dim>,
    /// Image ports: the encoding the node emits, or (inputs) that it is an
    /// image port at all (any of rgb8/bgr8/jpeg/png is accepted and decoded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoding: Option<String>,
    /// Inputs only: the node cannot work without it.
    #[serde(default = "yes", skip_serializing_if = "is_true")]
    pub required: bool,
    /// Accept NaN/inf (default: rejected).
    #[serde(default, skip_serializing_if = "is_false")]
    pub allow_nonfinite: bool,
    /// Inputs only: a dora timer (`dora/timer/millis/N`); the payload is ignored.
    #[serde(default, skip_serializing_if = "is_false")]
    pub timer: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl PortSpec {
    pub fn tensor(dtype: DType, shape: &[Dim]) -> Self {
        Self {
            dtype,
            shape: shape.to_vec(),
            encoding: None,
            required: true,
            allow_nonfinite: false,
            timer: false,
            description: None,
        }
    }
    /// A tick from a dora timer (`source: dora/timer/millis/N`), delivered as empty text.
    pub fn timer() -> Self {
        Self { timer: true, ..Self::text() }
    }
    /// Let NaN/inf through to the node (for nodes that must see and handle them).
    pub fn nonfinite(mut self) -> Self {
        self.allow_nonfinite = true;
        self
    }
    pub fn image(height: Dim, width: Dim) -> Self {
        Self { encoding: Some("rgb8".into()), ..Self::tensor(DType::Uint8, &[height, width, Dim::Fixed(3)]) }
    }
    pub fn text() -> Self {
        Self::tensor(DType::Utf8, &[])
    }
    pub fn optional(mut self) -> Self {
        self.required = false;
        self
    }
    pub fn describe(mut self, d: &str) -> Self {
        self.description = Some(d.into());
        self
    }

    pub fn is_image(&self) -> bool {
        self.encoding.is_some()
    }

    /// `f32 [K, 4]` with bound symbols replaced by their values.
    pub fn display(&self, bindings: &Bindings) -> String {
        if self.shape.is_empty() {
            return self.dtype.short().to_string();
        }
        let dims: Vec<String> = self
            .shape
            .iter()
            .map(|d| match d {
                Dim::Sym(s) => bindings.get(s).map(|v| v.to_string()).unwrap_or_else(|| s.clone()),
                Dim::Fixed(n) => n.to_string(),
            })
            .collect();
        format!("{} [{}]", self.dtype.short(), dims.join(", "))
    }

    /// Checks an arrived message's dtype and shape.
    pub fn check(&self, port: &str, dtype: DType, shape: &[usize], bindings: &Bindings) -> Result<(), MsgError> {
        let mismatch = || MsgError::Mismatch {
            port: port.into(),
            expected: self.display(bindings),
            got: format!("{} {:?}", dtype.short(), shape),
        };
        if dtype != self.dtype {
            return Err(mismatch());
        }
        if self.shape.is_empty() {
            return Ok(());
        }
        if shape.len() != self.shape.len() {
            return Err(mismatch());
        }
        let mut local: BTreeMap<&str, usize> = BTreeMap::new();
        for (d, &got) in self.shape.iter().zip(shape) {
            let ok = match d {
                Dim::Fixed(n) => *n == got,
                Dim::Sym(s) => match bindings.get(s) {
                    Some(&v) => v == got,
                    None => *local.entry(s.as_str()).or_insert(got) == got,
                },
            };
            if !ok {
                return Err(mismatch());
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamSpec {
    /// Environment variable (the node's `env:` in the graph) that sets it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub default: Option<usize>,
}

/// Values of the symbolic dimensions of one node instance.
pub type Bindings = BTreeMap<String, usize>;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSchema {
    pub node: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub params: BTreeMap<String, ParamSpec>,
    #[serde(default)]
    pub inputs: BTreeMap<String, PortSpec>,
    #[serde(default)]
    pub outputs: BTreeMap<String, PortSpec>,
    /// Groups of inputs of which at least one must be connected.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub required_one_of: Vec<Vec<String>>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SchemaError {
    #[error("env '{key}' = {value:?} sets dimension {sym}: expected a positive integer")]
    BadEnv { key: String, value: String, sym: String },
    #[error("schema of '{node}': {detail}")]
    Invalid { node: String, detail: String },
}

impl NodeSchema {
    pub fn new(node: &str, description: &str) -> Self {
        Self { node: node.into(), description: description.into(), ..Default::default() }
    }
    pub fn param(mut self, sym: &str, env: Option<&str>, default: Option<usize>) -> Self {
        self.params.insert(sym.into(), ParamSpec { env: env.map(str::to_string), default });
        self
    }
    pub fn input(mut self, name: &str, spec: PortSpec) -> Self {
        self.inputs.insert(name.into(), spec);
        self
    }
    pub fn output(mut self, name: &str, spec: PortSpec) -> Self {
        self.outputs.insert(name.into(), spec);
        self
    }

    pub fn from_yaml(text: &str) -> Result<Self, serde_yaml::Error> {
        serde_yaml::from_str(text)
    }
    pub fn to_yaml(&self) -> String {
        serde_yaml::to_string(self).unwrap_or_else(|e| format!("# cannot serialise schema: {e}\n"))
    }

    /// Every symbol used in a shape must be declared in `params`; one-of
    /// groups must name inputs.
    pub fn validate(&self) -> Result<(), SchemaError> {
        for (dir, ports) in [("input", &self.inputs), ("output", &self.outputs)] {
            for (name, spec) in ports {
                for d in &spec.shape {
                    if let Dim::Sym(s) = d {
                        if !self.params.contains_key(s) {
                            return Err(SchemaError::Invalid {
                                node: self.node.clone(),
                                detail: format!("{dir} '{name}' uses dimension '{s}', which is not declared under params"),
                            });
                        }
                    }
                }
            }
        }
        for group in &self.required_one_of {
            for p in group {
                if !self.inputs.contains_key(p) {
                    return Err(SchemaError::Invalid {
                        node: self.node.clone(),
                        detail: format!("required_one_of names '{p}', which is not an input"),
                    });
                }
            }
        }
        Ok(())
    }

    /// Binds symbolic dims from an environment (a graph node's `env:` or the
    /// process environment). Unset params without default stay free.
    pub fn bind(&self, env: &dyn Fn(&str) -> Option<String>) -> Result<Bindings, SchemaError> {
        let mut b = Bindings::new();
        for (sym, p) in &self.params {
            let from_env = p.env.as_deref().and_then(|k| env(k).map(|v| (k, v)));
            match from_env {
                Some((k, v)) => {
                    let n = v.trim().parse::<usize>().ok().filter(|&n| n > 0).ok_or_else(|| SchemaError::BadEnv {
                        key: k.into(),
                        value: v.clone(),
                        sym: sym.clone(),
                    })?;
                    b.insert(sym.clone(), n);
                }
                None => {
                    if let Some(d) = p.default {
                        b.insert(sym.clone(), d);
                    }
                }
            }
        }
        Ok(b)
    }
}

/// Unifies two port specs across a connection. Returns a human-readable
/// reason on mismatch: dtype, rank, or a dimension that cannot agree.
pub fn unify(out: &PortSpec, out_b: &Bindings, inp: &PortSpec, in_b: &Bindings) -> Result<(), String> {
    if out.dtype != inp.dtype {
        return Err(format!("dtype mismatch: output is {}, input expects {}", out.display(out_b), inp.display(in_b)));
    }
    if out.shape.is_empty() || inp.shape.is_empty() {
        return Ok(());
    }
    if out.shape.len() != inp.shape.len() {
        return Err(format!("rank mismatch: output is {}, input expects {}", out.display(out_b), inp.display(in_b)));
    }
    // Free symbols on either side may take any value, but consistently.
    let mut free_out: BTreeMap<&str, usize> = BTreeMap::new();
    let mut free_in: BTreeMap<&str, usize> = BTreeMap::new();
    for (i, (a, b)) in out.shape.iter().zip(&inp.shape).enumerate() {
        let va = resolve(a, out_b);
        let vb = resolve(b, in_b);
        let ok = match (va, vb) {
            (Some(x), Some(y)) => x == y,
            (Some(x), None) => bind_free(&mut free_in, b, x),
            (None, Some(y)) => bind_free(&mut free_out, a, y),
            (None, None) => true,
        };
        if !ok {
            return Err(format!(
                "shape mismatch at dim {i}: output is {}, input expects {}",
                out.display(out_b),
                inp.display(in_b)
            ));
        }
    }
    Ok(())
}

fn resolve(d: &Dim, b: &Bindings) -> Option<usize> {
    match d {
        Dim::Fixed(n) => Some(*n),
        Dim::Sym(s) => b.get(s).copied(),
    }
}

fn bind_free<'a>(free: &mut BTreeMap<&'a str, usize>, d: &'a Dim, v: usize) -> bool {
    match d {
        Dim::Sym(s) => *free.entry(s.as_str()).or_insert(v) == v,
        Dim::Fixed(n) => *n == v,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schema() -> NodeSchema {
        NodeSchema::new("denoiser", "")
            .param("K", Some("CHUNK"), Some(10))
            .param("D", None, Some(4))
            .param("F", None, None)
            .input("prior", PortSpec::tensor(DType::Float32, &[Dim::Sym("K".into()), Dim::Sym("D".into())]))
            .input("feat", PortSpec::tensor(DType::Float32, &[Dim::Sym("F".into()), Dim::Sym("F".into())]))
    }

    #[test]
    fn check_reports_expected_and_got() {
        let s = schema();
        let b = s.bind(&|_| None).unwrap();
        let p = &s.inputs["prior"];
        assert!(p.check("prior", DType::Float32, &[10, 4], &b).is_ok());
        let e = p.check("prior", DType::Float32, &[10, 7], &b).unwrap_err();
        assert_eq!(e.to_string(), "port 'prior': expected f32 [10, 4], got f32 [10, 7]");
        let e = p.check("prior", DType::Int64, &[10, 4], &b).unwrap_err();
        assert_eq!(e.to_string(), "port 'prior': expected f32 [10, 4], got i64 [10, 4]");
        // free symbol: any value, but the same within one message
        let f = &s.inputs["feat"];
        assert!(f.check("feat", DType::Float32, &[3, 3], &b).is_ok());
        assert!(f.check("feat", DType::Float32, &[3, 2], &b).is_err());
    }

    #[test]
    fn bind_reads_env_and_rejects_garbage() {
        let s = schema();
        let b = s.bind(&|k| (k == "CHUNK").then(|| "50".to_string())).unwrap();
        assert_eq!(b["K"], 50);
        let e = s.bind(&|k| (k == "CHUNK").then(|| "fifty".to_string())).unwrap_err();
        assert_eq!(e.to_string(), "env 'CHUNK' = \"fifty\" sets dimension K: expected a positive integer");
    }

    #[test]
    fn yaml_round_trip_and_validation() {
        let s = schema();
        let back = NodeSchema::from_yaml(&s.to_yaml()).unwrap();
        assert_eq!(back, s);
        assert!(s.validate().is_ok());
        let bad = NodeSchema::new("x", "").input("a", PortSpec::tensor(DType::Float32, &[Dim::Sym("Q".into())]));
        assert!(bad.validate().unwrap_err().to_string().contains("dimension 'Q'"));
        let e = NodeSchema::from_yaml("node: x\ninputs:\n  a: {dtype: float32, shap: [1]}\n").unwrap_err();
        assert!(e.to_string().contains("unknown field `shap`"), "{e}");
    }

    #[test]
    fn unify_across_connection() {
        let a = PortSpec::tensor(DType::Float32, &[Dim::Sym("K".into()), Dim::Fixed(4)]);
        let b = PortSpec::tensor(DType::Float32, &[Dim::Sym("M".into()), Dim::Fixed(4)]);
        let k10: Bindings = [("K".to_string(), 10)].into();
        let m10: Bindings = [("M".to_string(), 10)].into();
        let m5: Bindings = [("M".to_string(), 5)].into();
        assert!(unify(&a, &k10, &b, &m10).is_ok());
        assert!(unify(&a, &k10, &b, &Bindings::new()).is_ok());
        let e = unify(&a, &k10, &b, &m5).unwrap_err();
        assert_eq!(e, "shape mismatch at dim 0: output is f32 [10, 4], input expects f32 [5, 4]");
    }
}
