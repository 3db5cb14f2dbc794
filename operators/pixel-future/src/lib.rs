//! `pixel-future`: the pixel head's predicted future frame in the closed
//! loop, at the steps the trigger gate opens (paper Sec. "Memory-Grounded
//! Pixel Future Calibration", Fig. pixel_future_vis), for the rollout video.
//! In the paper both the gate and h_pix are training-time; this node runs
//! them at deployment only to show what the World Expert predicts. Nothing
//! it computes reaches the actions.
//!
//! Per plan `(episode, t)` it pairs, in any order:
//! - `world` (from `world-expert`): the transition tokens Z_tr;
//! - `action_chunk` (from `flow-denoiser`): the planned chunk, normalised,
//!   un-normalised here with the run's `stats.json`;
//! - `image_main`, `image_wrist` (from the sim): the step's camera views;
//! - `action` (the executed actions): a_{t-1} (the chunk's first action when
//!   the step has none, as at an episode's start).
//!
//! Then F_hat = h_lat(Z_tr) (main view); F_t = the frozen V-JEPA of the views;
//! the gate m_t from r_lat(F_hat, F_t) and the chunk's motion after a_{t-1}
//! (Eqs. latent_transition_score, transition_trigger, binary_trigger_gate,
//! with the run's `stage2.gate`); `gate` carries m_t for every plan. When it
//! opens, u_bar_v is retrieved with g_v(F_hat) from the bank's visual side
//! (Eq. visual_memory_query, coarse-to-fine) and h_pix(Up(Z_tr), Pi_v(u_bar_v))
//! goes out on `future` as an RGB8 image of the frame t + Delta, with
//! `target` = t + Delta, `r_lat` and `best_sim` (the retrieval's best cosine).
//!
//! Env: `CHECKPOINT` (a stage-2 run with `model.world.pixel` and
//! `stage2.gate`), `MEMORY` (the stage-1 memory run), `VISUAL_BANK` (a full
//! bank of that memory: the visual side is needed, so not a deployment bank;
//! `scripts/unimpa_data.sh DATA` makes `DATA/features/bank-memory-small.umb`), `VJEPA`
//! (the V-JEPA model of the run's feature cache), `VJEPA_CONFIG`, `SEED`
//! (the random gate variant's draws).

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use std::path::Path;
use unimpa_datasets::Normalizer;
use unimpa_model::bank::Bank;
use unimpa_model::pixel::unpatchify_rgb8;
use unimpa_model::retrieval::{Mode, Window};
use unimpa_model::run::{load_run, GateConfig, LoadedRun};
use unimpa_model::trigger::{chunk_motion, decide, latent_score, ActionSpace, Decision};
use unimpa_model::Rng;
use unimpa_msg::meta::{carry_ids, episode_step};
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{
    Bindings, DType, Dim, ImageMsg, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec,
    TensorMsg,
};
use visual_memory::VisualMemory;

/// The camera ports, in the run's view order.
pub const VIEW_PORTS: [&str; 2] = ["image_main", "image_wrist"];
/// Steps of camera views kept while their plan may still come.
const KEEP_STEPS: usize = 16;

/// What the pixel future needs of a stage-2 run: its model (h_lat, h_pix),
/// gate, horizon Delta and action statistics, and the visual memory.
pub struct FutureModel {
    pub run: LoadedRun,
    pub memory: VisualMemory,
    pub gate: GateConfig,
    pub horizon: usize,
    pub space: ActionSpace,
    action_norm: Normalizer,
    /// h_pix's output: side and patch size.
    pub image_size: usize,
    patch_size: usize,
}

/// One gate decision and, when it opened, the predicted frame.
pub struct Future {
    pub decision: Decision,
    /// The frame t + Delta, when the gate opened.
    pub frame: Option<FutureFrame>,
}

pub struct FutureFrame {
    /// h_pix's output: patches `[Q, 3 p^2]` in [0, 1], flattened.
    pub patches: Vec<f32>,
    /// The same as RGB8 `[image_size, image_size, 3]`.
    pub rgb: Vec<u8>,
    /// The best cosine similarity of the visual retrieval.
    pub best_sim: f32,
}

impl FutureModel {
    /// `run` must have a pixel head and `stage2.gate`; `memory` is checked
    /// against the pixel head's memory width and the latent head's features.
    pub fn new(run: LoadedRun, memory: VisualMemory) -> anyhow::Result<Self> {
        let origin = run.dir.display().to_string();
        let m = &run.cfg.model;
        let w = m.world.as_ref().with_context(|| format!("{origin}: preset {} has no World Expert", m.preset))?;
        let p = w.pixel.clone().with_context(|| {
            format!("{origin}: the model has no pixel head (key 'model.world.pixel'); use a run trained with L_pix")
        })?;
        let s2 = run.cfg.stage2.as_ref().with_context(|| format!("{origin}: the run has no 'stage2' section"))?;
        let gate = s2.gate.clone().with_context(|| format!("{origin}: the run has no 'stage2.gate'"))?;
        let c = &memory.mem.cfg;
        if c.d_m != p.memory_dim {
            bail!("memory d_m = {}, the pixel head reads memory_dim = {} ({origin})", c.d_m, p.memory_dim);
        }
        if c.feature_tokens != w.latent_tokens || c.feature_dim != w.latent_dim {
            bail!(
                "memory features [N_v={}, d_f={}], the latent head predicts [{}, {}] ({origin})",
                c.feature_tokens,
                c.feature_dim,
                w.latent_tokens,
                w.latent_dim
            );
        }
        let stats = unimpa_datasets::reader::read_stats_json(&run.dir.join(unimpa_model::run::files::STATS))?;
        let feature = &run.cfg.data.action;
        let s = stats.get(feature).with_context(|| format!("{origin}/stats.json: no statistics for '{feature}'"))?;
        let norm = &run.cfg.data.norm;
        let mode = unimpa_datasets::NormMode::parse(norm)
            .with_context(|| format!("{origin}: data.norm = {norm:?}: expected mean_std, quantile or identity"))?;
        let action_norm = Normalizer::from_stats(feature, s, mode)?;
        let space = match m.action_dim {
            4 => ActionSpace::metaworld(),
            7 => ActionSpace::libero(),
            _ => ActionSpace::bimanual_joints(),
        };
        Ok(Self {
            horizon: s2.horizon,
            gate,
            space,
            action_norm,
            image_size: p.image_size,
            patch_size: p.patch_size,
            memory,
            run,
        })
    }

    /// Loads the run, the memory run and a full bank of it.
    pub fn load(checkpoint: &Path, memory: &Path, bank: &Path) -> anyhow::Result<Self> {
        let run = load_run(checkpoint, &Device::Cpu)?;
        let lm = memory_trainer::LoadedMemory::load(memory, &Device::Cpu)
            .with_context(|| format!("memory run {}", memory.display()))?;
        let h = unimpa_model::bank::read_header(bank).with_context(|| format!("bank {}", bank.display()))?;
        if h.layout.views != lm.cfg.views {
            bail!(
                "bank {}: {} visual views, the memory run has {} (a deployment bank keeps none: build a full bank with \
                 `unimpa memory bank`)",
                bank.display(),
                h.layout.views,
                lm.cfg.views
            );
        }
        let bk = Bank::open(bank).with_context(|| format!("bank {}", bank.display()))?;
        let mode = Mode::CoarseToFine { tau: lm.cfg.tau as f32, window: Window::Causal(lm.cfg.causal_history) };
        Self::new(run, VisualMemory::new(lm, bk, mode)?)
    }

    /// F_hat_{t+Delta} of the main view, `[N_v * d_f]`, from Z_tr `[1, N_w, w]`.
    pub fn latent_main(&self, z_tr: &Tensor) -> anyhow::Result<Vec<f32>> {
        Ok(self.run.policy.latent(z_tr)?.narrow(1, 0, 1)?.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Normalised `[K * D]` chunk (the denoiser's output) -> raw actions.
    pub fn unnormalize_chunk(&self, chunk: &mut [f32]) {
        self.action_norm.unnormalize(chunk);
    }

    /// The gate m_t, then (when open) u_bar_v and h_pix: `f_main` = F_t of the
    /// main view, `a_prev` = a_{t-1}, `chunk` = the raw planned `[K * D]`,
    /// `u` the random variant's draw, `exclude` an episode the retrieval leaves
    /// out (`u64::MAX`: none).
    pub fn step(
        &self,
        z_tr: &Tensor,
        f_hat_main: &[f32],
        f_main: &[f32],
        a_prev: &[f32],
        chunk: &[f32],
        u: f32,
        exclude: u64,
    ) -> anyhow::Result<Future> {
        if f_hat_main.len() != f_main.len() {
            bail!("F_hat has {} values, F_t {}", f_hat_main.len(), f_main.len());
        }
        let r = latent_score(f_hat_main, f_main, 1e-6);
        let d = a_prev.len();
        let motion = chunk_motion(&self.space, a_prev, chunk, d).map_err(anyhow::Error::msg)?;
        let decision = decide(self.gate.variant, &self.gate.thresholds, r, &motion, u);
        if !decision.m {
            return Ok(Future { decision, frame: None });
        }
        let (vals, best) = self.memory.retrieve_view_excluding(0, f_hat_main, exclude)?;
        let c = &self.memory.mem.cfg;
        let u_bar = Tensor::from_vec(vals, (1, c.visual_tokens(), c.d_m), &Device::Cpu)?;
        let patches = self.run.policy.pixel(z_tr, &u_bar)?.flatten_all()?.to_vec1::<f32>()?;
        let rgb = unpatchify_rgb8(&patches, self.image_size, self.patch_size);
        Ok(Future { decision, frame: Some(FutureFrame { patches, rgb, best_sim: best }) })
    }
}

#[derive(Default)]
struct Pending {
    z_tr: Option<Tensor>,
    chunk: Option<Vec<f32>>,
    images: Vec<Option<(usize, usize, Vec<u8>)>>,
    meta: MetadataParameters,
}

pub struct PixelFutureNode {
    pub model: FutureModel,
    enc: vjepa_encoder::FrozenEncoder,
    seed: u64,
    views: usize,
    pending: BTreeMap<(i64, i64), Pending>,
    /// Executed actions by (episode, step), the last few.
    executed: BTreeMap<(i64, i64), Vec<f32>>,
    pub plans: u64,
    pub fired: u64,
}

impl PixelFutureNode {
    pub fn new(model: FutureModel, enc: vjepa_encoder::FrozenEncoder, seed: u64) -> anyhow::Result<Self> {
        let m = &model.run.cfg.model;
        let w = m.world.as_ref().context("no World Expert")?;
        if enc.feature_dim() != w.latent_dim || enc.tokens != w.latent_tokens {
            bail!(
                "VJEPA gives [N_v={}, d_f={}], the run's latent head predicts [{}, {}]: use the V-JEPA model of its feature cache",
                enc.tokens,
                enc.feature_dim(),
                w.latent_tokens,
                w.latent_dim
            );
        }
        if m.views > VIEW_PORTS.len() {
            bail!("the run has {} views; this node reads {}", m.views, VIEW_PORTS.len());
        }
        let views = m.views;
        Ok(Self { model, enc, seed, views, pending: BTreeMap::new(), executed: BTreeMap::new(), plans: 0, fired: 0 })
    }

    fn slot(&mut self, key: (i64, i64)) -> &mut Pending {
        let views = self.views;
        self.pending.entry(key).or_insert_with(|| Pending { images: vec![None; views], ..Pending::default() })
    }

    fn try_emit(&mut self, key: (i64, i64), out: &mut Outputs) -> anyhow::Result<()> {
        let ready =
            self.pending.get(&key).is_some_and(|p| p.z_tr.is_some() && p.chunk.is_some() && p.images.iter().all(Option::is_some));
        if !ready {
            // Views of steps that were never planned are the normal case (one plan
            // every few steps): the oldest are let go without a word. A plan whose
            // views never came is logged.
            while self.pending.len() > KEEP_STEPS {
                if let Some((k, p)) = self.pending.pop_first() {
                    if p.z_tr.is_some() {
                        tracing::warn!(episode = k.0, step = k.1, "pixel future: the plan's camera views never came; dropped");
                    }
                }
            }
            return Ok(());
        }
        let Some(p) = self.pending.remove(&key) else { return Ok(()) };
        // Steps older than this plan are done with.
        self.pending.retain(|k, _| *k > key);
        let (Some(z), Some(mut chunk)) = (p.z_tr, p.chunk) else { return Ok(()) };
        let views: Vec<(usize, usize, &[u8])> = p.images.iter().flatten().map(|(w, h, b)| (*w, *h, b.as_slice())).collect();
        let f = self.enc.encode_rgb8(&views)?;
        let f_main = f.get(0)?.flatten_all()?.to_vec1::<f32>()?;
        let f_hat = self.model.latent_main(&z)?;
        self.model.unnormalize_chunk(&mut chunk);
        let d = self.model.run.cfg.model.action_dim;
        let (a_prev, source) = match self.executed.get(&(key.0, key.1 - 1)) {
            Some(a) => (a.clone(), "executed"),
            None => (chunk[..d].to_vec(), "chunk"),
        };
        self.executed.retain(|k, _| k.0 == key.0 && k.1 >= key.1 - 1);
        let u = Rng::derive(self.seed, key.0 as u64, key.1 as u64).uniform() as f32;
        let fut = self.model.step(&z, &f_hat, &f_main, &a_prev, &chunk, u, u64::MAX)?;
        let dec = &fut.decision;
        let mut meta = MetadataParameters::new();
        carry_ids(&p.meta, &mut meta);
        meta.insert("r_lat".into(), Parameter::Float(f64::from(dec.r_lat)));
        for (k, v) in [("b_p", dec.b_p), ("b_r", dec.b_r), ("b_g", dec.b_g)] {
            meta.insert(k.into(), Parameter::Integer(i64::from(v)));
        }
        meta.insert("a_prev".into(), Parameter::String(source.into()));
        out.tensor("gate", &TensorMsg::from_vec(&[1], vec![if dec.m { 1.0f32 } else { 0.0 }])?, &meta)?;
        self.plans += 1;
        if let Some(FutureFrame { rgb, best_sim: best, .. }) = fut.frame {
            self.fired += 1;
            meta.insert("target".into(), Parameter::Integer(key.1 + self.model.horizon as i64));
            meta.insert("best_sim".into(), Parameter::Float(f64::from(best)));
            let s = self.model.image_size;
            out.image("future", &ImageMsg::from_rgb8(s, s, rgb)?, &meta)?;
        }
        if self.plans % 100 == 0 {
            tracing::info!(plans = self.plans, rate = self.fired as f64 / self.plans as f64, "pixel future: gate firing rate");
        }
        Ok(())
    }
}

impl Operator for PixelFutureNode {
    fn schema() -> NodeSchema {
        let s = || Dim::Sym("S".into());
        let sym = |n: &str| Dim::Sym(n.into());
        NodeSchema::new(
            "pixel-future",
            "Z_tr, the planned chunk and the step's views -> m_t, and h_pix's frame t + Delta when the gate opens (display)",
        )
        .param("S", Some("IMAGE_SIZE"), Some(128))
        .param("P", None, None)
        .param("K", Some("CHUNK"), Some(10))
        .param("D", Some("ACTION_DIM"), Some(4))
        .input("world", PortSpec::tensor(DType::Bundle, &[]).describe("world-expert output (z_tr), metadata episode/step"))
        .input(
            "action_chunk",
            PortSpec::tensor(DType::Float32, &[sym("K"), sym("D")]).describe("normalised chunk [K, D] of the plan"),
        )
        .input("image_main", PortSpec::image(s(), s()).describe("main camera view, metadata episode/step"))
        .input("image_wrist", PortSpec::image(s(), s()).optional().describe("wrist camera view"))
        .input("action", PortSpec::tensor(DType::Float32, &[sym("D")]).optional().describe("executed action (a_{t-1})"))
        .output("gate", PortSpec::tensor(DType::Float32, &[Dim::Fixed(1)]).describe("m_t; metadata r_lat, b_p, b_r, b_g"))
        .output(
            "future",
            PortSpec::image(sym("P"), sym("P")).describe("h_pix's frame t + Delta; metadata target, r_lat, best_sim"),
        )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let ckpt = env_path(
            env,
            "CHECKPOINT",
            "a stage-2 run with a pixel head (model.world.pixel), e.g. checkpoints/unimpa-small-pix",
        )?;
        let mem = env_path(env, "MEMORY", "the stage-1 memory run the bank was built with")?;
        let bank = env_path(
            env,
            "VISUAL_BANK",
            "a full bank of MEMORY with its visual side (a deployment bank has none): `bash scripts/unimpa_data.sh \
             data/demo` makes data/demo/features/bank-memory-small.umb; pass it with --set VISUAL_BANK=<absolute path>",
        )?;
        let vjepa = env_path(env, "VJEPA", "the V-JEPA model of the run's feature cache")?;
        let model = FutureModel::load(&ckpt, &mem, &bank)?;
        let m = &model.run.cfg.model;
        if (b["K"], b["D"]) != (m.chunk, m.action_dim) {
            bail!(
                "env CHUNK = {}, ACTION_DIM = {}: the run {} plans [{}, {}]",
                b["K"],
                b["D"],
                ckpt.display(),
                m.chunk,
                m.action_dim
            );
        }
        let tokens = model.run.cfg.model.world.as_ref().map_or(16, |w| w.latent_tokens);
        let enc = vjepa_encoder::FrozenEncoder::load(&vjepa, env("VJEPA_CONFIG").as_deref(), tokens)
            .with_context(|| format!("env VJEPA={}", vjepa.display()))?;
        let seed = env_parse(env, "SEED", 0u64, "a non-negative integer")?;
        tracing::info!(checkpoint = %ckpt.display(), bank = %bank.display(), entries = model.memory.bank.len(), "pixel-future loaded");
        Self::new(model, enc, seed)
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        let port = input.port;
        let key = episode_step(p, port)?;
        match (port, &input.payload) {
            ("world", Payload::Bundle(b)) => {
                // Only Z_tr: the world K/V are the denoiser's.
                let z_tr = world_expert::decode_z_tr(b, &self.model.run.cfg.model, &Device::Cpu)?;
                let slot = self.slot(key);
                slot.z_tr = Some(z_tr);
                slot.meta = p.clone();
                self.try_emit(key, out)
            }
            ("action_chunk", Payload::Tensor(t)) => {
                let m = &self.model.run.cfg.model;
                let (k, d) = (m.chunk, m.action_dim);
                if t.shape != [k, d] {
                    bail!("port 'action_chunk': shape {:?}, this run plans [{k}, {d}]", t.shape);
                }
                let v = t.values::<f32>()?.into_owned();
                if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
                    bail!("port 'action_chunk': non-finite value {bad} at episode {} step {}; dropped", key.0, key.1);
                }
                self.slot(key).chunk = Some(v);
                self.try_emit(key, out)
            }
            ("action", Payload::Tensor(t)) => {
                let d = self.model.run.cfg.model.action_dim;
                let v = t.values::<f32>()?.into_owned();
                if v.len() != d || v.iter().any(|x| !x.is_finite()) {
                    bail!("port 'action': expected {d} finite values, got {:?}; dropped", v);
                }
                self.executed.insert(key, v);
                while self.executed.len() > KEEP_STEPS {
                    self.executed.pop_first();
                }
                Ok(())
            }
            (port, Payload::Image(img)) => {
                let Some(v) = VIEW_PORTS.iter().position(|x| *x == port) else { bail!("port '{port}': not a camera port") };
                if v >= self.views {
                    return Ok(());
                }
                let rgb = (img.width, img.height, img.rgb().to_vec());
                self.slot(key).images[v] = Some(rgb);
                self.try_emit(key, out)
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        tracing::info!(plans = self.plans, fired = self.fired, "pixel future: done");
        Ok(())
    }
}
