//! `trigger-gate` (training only; paper Eqs. latent_transition_score,
//! transition_trigger, binary_trigger_gate and the appendix's joint-space
//! gate): for each frame, `predicted` F_hat_{t+Delta} and `current` F_t
//! (V-JEPA tokens `[V, N_v, d_f]`; the main view is view 0) and `actions`
//! `[a_{t-1}, a_t .. a_{t+K-1}]` (`[K + 1, D]`), paired by episode/step
//! metadata in any order, give `gate` = `[m_t]` (0 or 1) with `r_lat`,
//! `b_p`, `b_r`, `b_g` as metadata. The firing rate is logged every 500 frames.
//!
//! Env: `VARIANT` (latent+action, latent-only, action-only, dense, random),
//! `RATE` (random), `SEED`, `ETA_LAT`, `ETA_P`, `ETA_R`, `ETA_G`, `ETA_Q`,
//! `ACTION_SPACE` (metaworld, libero, bimanual-joints).

use anyhow::bail;
use std::collections::BTreeMap;
use unimpa_model::trigger::{chunk_motion, decide, latent_score, ActionSpace, GateVariant, Thresholds};
use unimpa_model::Rng;
use unimpa_msg::meta::{carry_ids, get_int};
use unimpa_msg::node::env_parse;
use unimpa_msg::{
    Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec, TensorMsg,
};

#[derive(Default)]
struct Pending {
    predicted: Option<Vec<f32>>,
    current: Option<Vec<f32>>,
    actions: Option<Vec<f32>>,
    meta: MetadataParameters,
}

pub struct TriggerGate {
    variant: GateVariant,
    th: Thresholds,
    space: ActionSpace,
    seed: u64,
    main_len: usize,
    d: usize,
    pending: BTreeMap<(i64, i64), Pending>,
    pub frames: u64,
    pub fired: u64,
}

pub fn parse_variant(s: &str, rate: f32) -> anyhow::Result<GateVariant> {
    Ok(match s {
        "latent+action" => GateVariant::LatentAction,
        "latent-only" => GateVariant::LatentOnly,
        "action-only" => GateVariant::ActionOnly,
        "dense" => GateVariant::Dense,
        "random" => {
            if !(0.0..=1.0).contains(&rate) {
                bail!("env RATE = {rate}: expected a firing probability in [0, 1]");
            }
            GateVariant::Random { rate }
        }
        other => bail!("env VARIANT = {other:?}: expected latent+action, latent-only, action-only, dense or random"),
    })
}

impl TriggerGate {
    fn try_emit(&mut self, key: (i64, i64), out: &mut Outputs) -> anyhow::Result<()> {
        let ready = self.pending.get(&key).is_some_and(|p| p.predicted.is_some() && p.current.is_some() && p.actions.is_some());
        if !ready {
            // Keep at most a few frames waiting; the oldest are dropped (logged).
            while self.pending.len() > 16 {
                if let Some((k, _)) = self.pending.pop_first() {
                    tracing::warn!(episode = k.0, step = k.1, "trigger gate: inputs for this frame never completed; dropped");
                }
            }
            return Ok(());
        }
        let Some(p) = self.pending.remove(&key) else { return Ok(()) };
        let (Some(fh), Some(f), Some(a)) = (p.predicted, p.current, p.actions) else { return Ok(()) };
        let r = latent_score(&fh[..self.main_len], &f[..self.main_len], 1e-6);
        let m = chunk_motion(&self.space, &a[..self.d], &a[self.d..], self.d).map_err(anyhow::Error::msg)?;
        let u = Rng::derive(self.seed, key.0 as u64, key.1 as u64).uniform() as f32;
        let dec = decide(self.variant, &self.th, r, &m, u);
        let mut meta = MetadataParameters::new();
        carry_ids(&p.meta, &mut meta);
        meta.insert("r_lat".into(), Parameter::Float(f64::from(r)));
        for (k, v) in [("b_p", dec.b_p), ("b_r", dec.b_r), ("b_g", dec.b_g)] {
            meta.insert(k.into(), Parameter::Integer(i64::from(v)));
        }
        out.tensor("gate", &TensorMsg::from_vec(&[1], vec![if dec.m { 1.0f32 } else { 0.0 }])?, &meta)?;
        self.frames += 1;
        self.fired += u64::from(dec.m);
        if self.frames % 500 == 0 {
            tracing::info!(frames = self.frames, rate = self.fired as f64 / self.frames as f64, "trigger gate firing rate");
        }
        Ok(())
    }
}

impl Operator for TriggerGate {
    fn schema() -> NodeSchema {
        let sym = |s: &str| Dim::Sym(s.into());
        let feats = || PortSpec::tensor(DType::Float32, &[sym("V"), sym("NV"), sym("DF")]);
        NodeSchema::new("trigger-gate", "F_hat, F and the action chunk -> binary gate m_t for the pixel loss (training only)")
            .param("V", Some("VIEWS"), Some(2))
            .param("NV", Some("TOKENS"), Some(16))
            .param("DF", Some("FEATURE_DIM"), Some(128))
            .param("KP", Some("CHUNK_PLUS_PREV"), Some(11))
            .param("D", Some("ACTION_DIM"), Some(4))
            .input("predicted", feats().describe("F_hat_{t+Delta} per view, metadata episode/step"))
            .input("current", feats().describe("F_t per view, metadata episode/step"))
            .input("actions", PortSpec::tensor(DType::Float32, &[sym("KP"), sym("D")]).describe("a_{t-1}, a_t .. a_{t+K-1}"))
            .output(
                "gate",
                PortSpec::tensor(DType::Float32, &[Dim::Fixed(1)]).describe("m_t in {0, 1}; metadata r_lat, b_p, b_r, b_g"),
            )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let rate: f32 = env_parse(env, "RATE", 0.2, "a probability")?;
        let variant = parse_variant(&env("VARIANT").unwrap_or_else(|| "latent+action".into()), rate)?;
        let th = Thresholds {
            eta_lat: env_parse(env, "ETA_LAT", 0.3, "a number")?,
            eta_p: env_parse(env, "ETA_P", 0.8, "a number")?,
            eta_r: env_parse(env, "ETA_R", 0.8, "a number")?,
            eta_g: env_parse(env, "ETA_G", 0.5, "a number")?,
            eta_q: env_parse(env, "ETA_Q", 0.2, "a number")?,
        };
        let space = match env("ACTION_SPACE").as_deref().unwrap_or("metaworld") {
            "metaworld" => ActionSpace::metaworld(),
            "libero" => ActionSpace::libero(),
            "bimanual-joints" => ActionSpace::bimanual_joints(),
            other => bail!("env ACTION_SPACE = {other:?}: expected metaworld, libero or bimanual-joints"),
        };
        let d = b["D"];
        if d < space.min_dim() {
            bail!("env ACTION_DIM = {d}: ACTION_SPACE needs at least {} dims", space.min_dim());
        }
        if b["KP"] < 2 {
            bail!("env CHUNK_PLUS_PREV = {}: expected K + 1 >= 2 (a_{{t-1}} and at least one chunk action)", b["KP"]);
        }
        Ok(Self {
            variant,
            th,
            space,
            seed: env_parse(env, "SEED", 0, "a non-negative integer")?,
            main_len: b["NV"] * b["DF"],
            d,
            pending: BTreeMap::new(),
            frames: 0,
            fired: 0,
        })
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        let port = input.port;
        let (Some(e), Some(t)) = (get_int(p, port, "episode")?, get_int(p, port, "step")?) else {
            bail!("port '{port}': missing metadata 'episode'/'step'");
        };
        let Payload::Tensor(tm) = &input.payload else { bail!("port '{port}': unexpected {} payload", input.payload.kind()) };
        let v = tm.values::<f32>()?.into_owned();
        if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
            bail!("port '{port}': non-finite value {bad} at episode {e} step {t}; dropped");
        }
        let slot = self.pending.entry((e, t)).or_default();
        match port {
            "predicted" => slot.predicted = Some(v),
            "current" => slot.current = Some(v),
            "actions" => slot.actions = Some(v),
            other => bail!("port '{other}': not an input of the trigger gate"),
        }
        slot.meta = p.clone();
        self.try_emit((e, t), out)
    }
}
