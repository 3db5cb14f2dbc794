//! The pixel-future node: a plan's inputs pair by episode/step in any order;
//! the gate and the predicted frame equal the library's computation on the
//! same inputs (V-JEPA of the views, h_lat, the un-normalised chunk after
//! the executed a_{t-1}, visual retrieval, h_pix); a closed gate sends no
//! frame; malformed inputs are dropped and the node goes on; a deployment
//! bank and a run without a pixel head are refused by name.

use arrow::array::{ArrayRef, Float32Array, UInt8Array};
use candle_core::{Device, Tensor};
use pixel_future::{FutureModel, PixelFutureNode};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use unimpa_model::pixel::unpatchify_rgb8;
use unimpa_model::run::{init_run, load_run, tiny_train_config, unit_stats_json};
use unimpa_model::trigger::GateVariant;
use unimpa_model::{PolicyConfig, Rng};
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, ImageMsg, MetadataParameters, Parameter, TensorMsg};

const S: usize = 32;

/// A unimpa-tiny run with a 16-px pixel head reading the tiny memory's values
/// (d_m 16), horizon 2, the dense gate; actions normalised by mean 0.5, std 2.
fn pixel_run(dir: &Path, with_pixel: bool) {
    let mut cfg = tiny_train_config();
    cfg.model = PolicyConfig::preset("unimpa-tiny").unwrap();
    if with_pixel {
        cfg.model.world.as_mut().unwrap().pixel = Some(
            serde_yaml::from_str(
                "{world_width: 24, world_tokens: 4, memory_dim: 16, width: 16, layers: 1, heads: 2, image_size: 16, patch_size: 4}",
            )
            .unwrap(),
        );
    }
    cfg.stage2 = Some(
        serde_yaml::from_str(
            "{lambda_lat: 1.0, horizon: 2, gate: {variant: dense, thresholds: {eta_lat: 0.05, eta_p: 0.5, eta_r: 0.8, eta_g: 0.5}}}",
        )
        .unwrap(),
    );
    let mut stats: serde_json::Value =
        serde_json::from_str(&unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
    stats["action"]["mean"] = serde_json::json!([0.5, 0.5, 0.5, 0.5]);
    stats["action"]["std"] = serde_json::json!([2.0, 2.0, 2.0, 2.0]);
    init_run(dir, &cfg, 3, &stats.to_string()).unwrap();
}

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/tiny_a_seed1")
}

fn env_of(run: &Path, mem: &Path, bank: &Path) -> impl Fn(&str) -> Option<String> {
    let (run, mem, bank, fx) = (run.to_owned(), mem.to_owned(), bank.to_owned(), fixture());
    move |k: &str| match k {
        "CHECKPOINT" => Some(run.display().to_string()),
        "MEMORY" => Some(mem.display().to_string()),
        "VISUAL_BANK" => Some(bank.display().to_string()),
        "VJEPA" => Some(fx.display().to_string()),
        "IMAGE_SIZE" => Some(S.to_string()),
        "CHUNK" => Some("4".into()),
        "ACTION_DIM" => Some("4".into()),
        _ => None,
    }
}

fn ids(mut p: MetadataParameters, e: i64, t: i64) -> MetadataParameters {
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("step".into(), Parameter::Integer(t));
    p
}

fn image(seed: u64, e: i64, t: i64) -> (Vec<u8>, ArrayRef, MetadataParameters) {
    let rgb: Vec<u8> = Rng::new(seed).normals(S * S * 3).iter().map(|x| (128.0 + 40.0 * x).clamp(0.0, 255.0) as u8).collect();
    let (p, a) = ImageMsg::from_rgb8(S, S, rgb.clone()).unwrap().encode();
    (rgb, a, ids(p, e, t))
}

fn tensor(shape: &[usize], v: &[f32], e: i64, t: i64) -> (ArrayRef, MetadataParameters) {
    let m = TensorMsg::from_vec(shape, v.to_vec()).unwrap();
    (Arc::new(Float32Array::from(v.to_vec())), ids(m.params(), e, t))
}

/// The world message of a plan (Z_tr and the world K/V of a random observation), and Z_tr.
fn world(fm: &FutureModel, seed: u64, e: i64, t: i64) -> (ArrayRef, MetadataParameters, Tensor) {
    let m = &fm.run.cfg.model;
    let s = m.vision.image_size;
    let tk = unimpa_model::tokenizer::WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens).encode("open the drawer");
    let obs = unimpa_model::Observation {
        images: Tensor::from_vec(Rng::new(seed).normals(m.views * 3 * s * s), (1, m.views, 3, s, s), &Device::Cpu).unwrap(),
        text: tk.ids,
        text_valid: tk.valid,
        state: Tensor::from_slice(&[0.3f32, -0.1, 0.2, 0.0], (1, 4), &Device::Cpu).unwrap(),
        prior: None,
        privileged: None,
    };
    let cache = fm.run.policy.prefix_cache(&obs).unwrap();
    let (z, mut kv) = fm.run.policy.world_tokens(&cache).unwrap().unwrap();
    kv.next_pos = vec![kv.len() as u32];
    let mut store = Vec::new();
    let b = world_expert::encode_world(&z, &kv, &mut store).unwrap();
    let mut buf = vec![0u8; b.byte_len()];
    b.write_into(&mut buf);
    (Arc::new(UInt8Array::from(buf)), ids(b.params(), e, t), z)
}

fn port_of<'a>(out: &'a [(String, Outgoing)], port: &str) -> Option<(&'a MetadataParameters, &'a ArrayRef)> {
    out.iter().find(|(p, _)| p == port).map(|(_, o)| match o {
        Outgoing::Array(m, a) => (m, a),
        Outgoing::Raw(..) => panic!("port {port}: expected an array"),
    })
}

#[test]
fn the_gated_frame_equals_the_library_and_bad_inputs_are_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    let mem = memory_trainer::testing::tiny_memory(&tmp.path().join("mem"), 4, 10).unwrap();
    let run = tmp.path().join("run");
    pixel_run(&run, true);
    let mut d = Dispatcher::<PixelFutureNode>::new(&env_of(&run, &mem.run, &mem.bank)).unwrap();
    assert_eq!(d.op.model.horizon, 2);

    // Plan (episode 3, step 6): the executed a_5 first, then the inputs out of order.
    let a5 = [0.1f32, -0.2, 0.3, 0.9];
    let (a, p) = tensor(&[4], &a5, 3, 5);
    assert!(d.handle("action", a, &p).is_empty());
    let chunk_n: Vec<f32> = Rng::new(4).normals(16).iter().map(|x| 0.5 * x).collect();
    let (a, p) = tensor(&[4, 4], &chunk_n, 3, 6);
    assert!(d.handle("action_chunk", a, &p).is_empty());
    let (main, a, p) = image(1, 3, 6);
    assert!(d.handle("image_main", a, &p).is_empty());
    // Views of steps that are never planned come and go without output.
    for t in 7..9 {
        let (_, a, p) = image(10 + t as u64, 3, t);
        assert!(d.handle("image_main", a, &p).is_empty());
    }
    let (wm, wp, z) = world(&d.op.model, 8, 3, 6);
    assert!(d.handle("world", wm, &wp).is_empty(), "the wrist view is still missing");
    let (wrist, a, p) = image(2, 3, 6);
    let out = d.handle("image_wrist", a, &p);
    assert_eq!(out.len(), 2, "gate and future");
    let (gm, ga) = port_of(&out, "gate").unwrap();
    assert_eq!(ga.as_any().downcast_ref::<Float32Array>().unwrap().value(0), 1.0);
    assert_eq!(gm.get("a_prev"), Some(&Parameter::String("executed".into())));
    let (fm, fa) = port_of(&out, "future").unwrap();
    assert_eq!(fm.get("step"), Some(&Parameter::Integer(6)));
    assert_eq!(fm.get("target"), Some(&Parameter::Integer(8)));
    let got = fa.as_any().downcast_ref::<UInt8Array>().unwrap().values().to_vec();
    assert_eq!(got.len(), 16 * 16 * 3);

    // The same by hand.
    let enc = vjepa_encoder::FrozenEncoder::load(&fixture(), None, 4).unwrap();
    let f = enc.encode_rgb8(&[(S, S, main.as_slice()), (S, S, wrist.as_slice())]).unwrap();
    let f_main = f.get(0).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let model = &d.op.model;
    let f_hat = model.latent_main(&z).unwrap();
    assert_eq!(f_hat.len(), 4 * 64);
    let mut chunk = chunk_n.clone();
    model.unnormalize_chunk(&mut chunk);
    assert!((chunk[0] - (0.5 + 2.0 * chunk_n[0])).abs() < 1e-6, "mean 0.5, std 2");
    let want = model.step(&z, &f_hat, &f_main, &a5, &chunk, 0.0, u64::MAX).unwrap();
    let frame = want.frame.unwrap();
    assert_eq!(got, frame.rgb);
    let Some(Parameter::Float(r)) = fm.get("r_lat") else { panic!("no r_lat") };
    assert!((*r as f32 - want.decision.r_lat).abs() < 1e-6 && want.decision.r_lat > 0.0);
    let Some(Parameter::Float(best)) = fm.get("best_sim") else { panic!("no best_sim") };
    assert!((*best as f32 - frame.best_sim).abs() < 1e-6 && (-1.0..=1.0 + 1e-5).contains(&frame.best_sim));
    // The RGB8 is h_pix's patches as a 16x16 image.
    assert_eq!(frame.patches.len(), 16 * 16 * 3);
    assert_eq!(frame.rgb, unpatchify_rgb8(&frame.patches, 16, 4));

    // A closed gate: `gate` = 0 and no frame. The first plan of an episode takes
    // a_{t-1} from the chunk.
    d.op.model.gate.variant = GateVariant::LatentOnly;
    d.op.model.gate.thresholds.eta_lat = 1e9;
    let (a, p) = tensor(&[4, 4], &chunk_n, 4, 0);
    d.handle("action_chunk", a, &p);
    for (port, seed) in [("image_main", 5), ("image_wrist", 6)] {
        let (_, a, p) = image(seed, 4, 0);
        d.handle(port, a, &p);
    }
    let (wm, wp, _) = world(&d.op.model, 9, 4, 0);
    let out = d.handle("world", wm, &wp);
    assert_eq!(out.len(), 1);
    let (gm, ga) = port_of(&out, "gate").unwrap();
    assert_eq!(ga.as_any().downcast_ref::<Float32Array>().unwrap().value(0), 0.0);
    assert_eq!(gm.get("a_prev"), Some(&Parameter::String("chunk".into())));
    assert_eq!((d.op.plans, d.op.fired), (2, 1));

    // Malformed: a NaN chunk (dropped by the node), a chunk of the wrong shape
    // and an image whose bytes do not match its size (dropped by the decoder).
    let mut nan = chunk_n.clone();
    nan[3] = f32::NAN;
    let (a, p) = tensor(&[4, 4], &nan, 5, 0);
    assert!(d.handle("action_chunk", a, &p).is_empty());
    let (a, p) = tensor(&[3, 4], &chunk_n[..12], 5, 0);
    assert!(d.handle("action_chunk", a, &p).is_empty());
    let (_, _, p) = image(7, 5, 0);
    assert!(d.handle("image_main", Arc::new(UInt8Array::from(vec![0u8; 10])), &p).is_empty());
    let bad = d.counters.failed.values().sum::<u64>() + d.counters.rejected.values().sum::<u64>();
    assert_eq!(bad, 3, "{:?}", d.counters);
    // ... and the node goes on: the same plan with good inputs is answered.
    d.op.model.gate.variant = GateVariant::Dense;
    let (a, p) = tensor(&[4, 4], &chunk_n, 5, 0);
    d.handle("action_chunk", a, &p);
    for (port, seed) in [("image_main", 5), ("image_wrist", 6)] {
        let (_, a, p) = image(seed, 5, 0);
        d.handle(port, a, &p);
    }
    let (wm, wp, _) = world(&d.op.model, 9, 5, 0);
    assert!(port_of(&d.handle("world", wm, &wp), "future").is_some());
}

#[test]
fn a_deployment_bank_and_a_run_without_pixel_head_are_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let mem = memory_trainer::testing::tiny_memory(&tmp.path().join("mem"), 4, 10).unwrap();
    let run = tmp.path().join("run");
    pixel_run(&run, true);
    let deploy = tmp.path().join("deploy.umb");
    unimpa_model::bank::Bank::open(&mem.bank).unwrap().export_action_side(&deploy).unwrap();
    let err = Dispatcher::<PixelFutureNode>::new(&env_of(&run, &mem.run, &deploy)).err().unwrap();
    assert!(format!("{err:#}").contains("0 visual views"), "{err:#}");
    let plain = tmp.path().join("plain");
    pixel_run(&plain, false);
    let err = Dispatcher::<PixelFutureNode>::new(&env_of(&plain, &mem.run, &mem.bank)).err().unwrap();
    assert!(format!("{err:#}").contains("model.world.pixel"), "{err:#}");
    // The run loads on its own: the refusal is the node's check, not a broken fixture.
    assert!(load_run(&plain, &Device::Cpu).is_ok());
    let env = env_of(&run, &mem.run, &mem.bank);
    let no_bank = move |k: &str| if k == "VISUAL_BANK" { None } else { env(k) };
    let err = Dispatcher::<PixelFutureNode>::new(&no_bank).err().unwrap();
    assert!(format!("{err:#}").contains("env VISUAL_BANK"), "{err:#}");
}
