//! `observation-sync`: the robot side's replacement for the sim's
//! observation group.
//!
//! dora-hub camera nodes (`opencv-video-capture`, RealSense, ...) send frames
//! whenever they have them: a flat `UInt8` array with `encoding` (`bgr8` by
//! default, or `rgb8`, `jpeg`, `png`), `width`, `height` and no notion of a
//! control step; an arm node sends its state the same way. The policy graph
//! reads stepped observations (`episode`/`step` on every message, like the
//! sim's). On every `tick` (a `dora/timer/millis/N` at the control rate) this
//! node stamps the newest frame of each camera and the newest state with the
//! next step and sends `image_main` / `image_wrist` (rgb8), `state` and, at
//! step 0, `instruction` (env `INSTRUCTION`), plus `episode` `reset`. A tick
//! where a required input is missing or older than `MAX_AGE_MS` is skipped
//! and counted (the policy holds; the safety envelope's watchdog stops the
//! arm if that goes on).

use anyhow::bail;
use std::time::{Duration, Instant};
use unimpa_msg::node::env_parse;
use unimpa_msg::{
    Bindings, DType, Dim, ImageMsg, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec,
    TensorMsg,
};

pub const CAMERAS: [&str; 2] = ["camera_main", "camera_wrist"];
const OUT_VIEWS: [&str; 2] = ["image_main", "image_wrist"];

pub struct ObservationSync {
    episode: i64,
    pub step: i64,
    instruction: String,
    views: usize,
    max_age: Duration,
    frames: Vec<Option<(Instant, ImageMsg)>>,
    state: Option<(Instant, Vec<f32>)>,
    pub skipped: u64,
}

impl ObservationSync {
    fn ids(&self) -> MetadataParameters {
        let mut m = MetadataParameters::new();
        m.insert("episode".into(), Parameter::Integer(self.episode));
        m.insert("step".into(), Parameter::Integer(self.step));
        m
    }

    /// One control tick at `now`: sends the stamped observation group, or skips.
    pub fn tick(&mut self, now: Instant, out: &mut Outputs) -> anyhow::Result<()> {
        let fresh = |t: &Instant| now.saturating_duration_since(*t) <= self.max_age;
        let missing: Vec<&str> = (0..self.views)
            .filter(|&v| !self.frames[v].as_ref().is_some_and(|(t, _)| fresh(t)))
            .map(|v| CAMERAS[v])
            .chain((!self.state.as_ref().is_some_and(|(t, _)| fresh(t))).then_some("state"))
            .collect();
        if !missing.is_empty() {
            self.skipped += 1;
            if self.skipped.is_power_of_two() {
                tracing::warn!(
                    ?missing,
                    skipped = self.skipped,
                    max_age_ms = self.max_age.as_millis() as u64,
                    "tick skipped: inputs missing or stale"
                );
            }
            return Ok(());
        }
        let ids = self.ids();
        if self.step == 0 {
            let mut m = ids.clone();
            m.insert("event".into(), Parameter::String("reset".into()));
            out.text("episode", &["reset"], &m)?;
            out.text("instruction", &[self.instruction.as_str()], &ids)?;
        }
        for v in 0..self.views {
            if let Some((_, img)) = &self.frames[v] {
                let rgb = ImageMsg::from_rgb8(img.width, img.height, img.rgb().to_vec())?;
                out.image(OUT_VIEWS[v], &rgb, &ids)?;
            }
        }
        if let Some((_, s)) = &self.state {
            out.tensor("state", &TensorMsg::from_vec(&[s.len()], s.clone())?, &ids)?;
        }
        self.step += 1;
        Ok(())
    }
}

impl Operator for ObservationSync {
    fn schema() -> NodeSchema {
        NodeSchema::new("observation-sync", "cameras + robot state -> stepped observations on each control tick")
            .param("SD", Some("STATE_DIM"), Some(4))
            .param("H", None, None)
            .param("W", None, None)
            .input("camera_main", PortSpec::image(Dim::Sym("H".into()), Dim::Sym("W".into())).describe("dora-hub camera image"))
            .input(
                "camera_wrist",
                PortSpec::image(Dim::Sym("H".into()), Dim::Sym("W".into())).optional().describe("second camera"),
            )
            .input("state", PortSpec::tensor(DType::Float32, &[Dim::Sym("SD".into())]).describe("robot state (raw units)"))
            .input("tick", PortSpec::timer().describe("dora/timer/millis/N: the control rate"))
            .output(
                "image_main",
                PortSpec::image(Dim::Sym("H".into()), Dim::Sym("W".into())).describe("rgb8, metadata episode/step"),
            )
            .output("image_wrist", PortSpec::image(Dim::Sym("H".into()), Dim::Sym("W".into())))
            .output("state", PortSpec::tensor(DType::Float32, &[Dim::Sym("SD".into())]))
            .output("instruction", PortSpec::text())
            .output("episode", PortSpec::text())
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, _b: &Bindings) -> anyhow::Result<Self> {
        let views: usize = env_parse(env, "VIEWS", 2, "1 or 2 cameras")?;
        if !(1..=2).contains(&views) {
            bail!("env VIEWS = {views}: expected 1 or 2 cameras");
        }
        let max_age: u64 = env_parse(env, "MAX_AGE_MS", 200, "milliseconds")?;
        Ok(Self {
            episode: env_parse(env, "EPISODE", 0, "an integer")?,
            step: 0,
            instruction: env("INSTRUCTION").unwrap_or_default(),
            views,
            max_age: Duration::from_millis(max_age),
            frames: vec![None; 2],
            state: None,
            skipped: 0,
        })
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let now = Instant::now();
        match (input.port, input.payload) {
            ("tick", _) => self.tick(now, out),
            ("state", Payload::Tensor(t)) => {
                self.state = Some((now, t.values::<f32>()?.into_owned()));
                Ok(())
            }
            (port, Payload::Image(img)) => {
                let Some(v) = CAMERAS.iter().position(|c| *c == port) else { bail!("port '{port}': not a camera port") };
                self.frames[v] = Some((now, img));
                Ok(())
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, UInt8Array};
    use std::sync::Arc;
    use unimpa_msg::node::Outgoing;
    use unimpa_msg::Dispatcher;

    /// Exactly what opencv-video-capture sends: the tick's metadata minus the
    /// timestamp, plus encoding / width / height / primitive.
    fn opencv_meta(encoding: &str, w: i64, h: i64) -> MetadataParameters {
        let mut m = MetadataParameters::new();
        m.insert("encoding".into(), Parameter::String(encoding.into()));
        m.insert("width".into(), Parameter::Integer(w));
        m.insert("height".into(), Parameter::Integer(h));
        m.insert("primitive".into(), Parameter::String("image".into()));
        m
    }

    #[test]
    fn dora_hub_frames_become_stepped_rgb_observations() {
        let env = |k: &str| match k {
            "INSTRUCTION" => Some("press the button".to_string()),
            "MAX_AGE_MS" => Some("1000".to_string()),
            _ => None,
        };
        let mut d = Dispatcher::<ObservationSync>::new(&env).unwrap();
        // Nothing yet: the tick is skipped.
        assert!(d.handle("tick", Arc::new(UInt8Array::from(Vec::<u8>::new())), &MetadataParameters::new()).is_empty());
        assert_eq!(d.op.skipped, 1);
        let (w, h) = (4usize, 2usize);
        let bgr: Vec<u8> = (0..w * h).flat_map(|i| [i as u8, 100, 200]).collect();
        assert!(d.handle("camera_main", Arc::new(UInt8Array::from(bgr)), &opencv_meta("bgr8", 4, 2)).is_empty());
        let png = unimpa_msg::image::encode_png(w, h, &vec![7u8; w * h * 3]).unwrap();
        assert!(d.handle("camera_wrist", Arc::new(UInt8Array::from(png)), &opencv_meta("png", 4, 2)).is_empty());
        assert!(d
            .handle(
                "state",
                Arc::new(Float32Array::from(vec![0.1f32, 0.2, 0.3, 0.4])),
                &TensorMsg::from_vec(&[4], vec![0f32; 4]).unwrap().params()
            )
            .is_empty());
        let out = d.handle("tick", Arc::new(UInt8Array::from(Vec::<u8>::new())), &MetadataParameters::new());
        let ports: Vec<&str> = out.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(ports, vec!["episode", "instruction", "image_main", "image_wrist", "state"]);
        for (_, o) in &out {
            let Outgoing::Array(m, _) = o else { panic!() };
            assert_eq!((m.get("episode"), m.get("step")), (Some(&Parameter::Integer(0)), Some(&Parameter::Integer(0))));
        }
        // bgr8 -> rgb8, channel order swapped, dora-hub metadata on the way out.
        let (_, Outgoing::Array(m, a)) = &out[2] else { panic!() };
        let img = ImageMsg::decode("image_main", a.clone(), m).unwrap();
        assert_eq!((img.width, img.height), (4, 2));
        assert_eq!(&img.rgb()[..6], &[200, 100, 0, 200, 100, 1]);
        let (_, Outgoing::Array(m, a)) = &out[3] else { panic!() };
        assert!(ImageMsg::decode("image_wrist", a.clone(), m).unwrap().rgb().iter().all(|&b| b == 7));
        // The next tick is step 1, without the episode start.
        let out = d.handle("tick", Arc::new(UInt8Array::from(Vec::<u8>::new())), &MetadataParameters::new());
        assert_eq!(out.len(), 3);
        let (_, Outgoing::Array(m, _)) = &out[0] else { panic!() };
        assert_eq!(m.get("step"), Some(&Parameter::Integer(1)));
        // A malformed frame (bytes do not match width x height) is dropped; the last good one stays.
        assert!(d.handle("camera_main", Arc::new(UInt8Array::from(vec![0u8; 5])), &opencv_meta("bgr8", 4, 2)).is_empty());
        assert_eq!(d.counters.rejected.values().sum::<u64>(), 1);
        assert_eq!(d.handle("tick", Arc::new(UInt8Array::from(Vec::<u8>::new())), &MetadataParameters::new()).len(), 3);
    }

    #[test]
    fn stale_inputs_skip_the_tick() {
        let env = |k: &str| match k {
            "VIEWS" => Some("1".to_string()),
            "MAX_AGE_MS" => Some("50".to_string()),
            _ => None,
        };
        let mut d = Dispatcher::<ObservationSync>::new(&env).unwrap();
        assert!(d.handle("camera_main", Arc::new(UInt8Array::from(vec![1u8; 12])), &opencv_meta("rgb8", 2, 2)).is_empty());
        assert!(d
            .handle(
                "state",
                Arc::new(Float32Array::from(vec![0f32; 4])),
                &TensorMsg::from_vec(&[4], vec![0f32; 4]).unwrap().params()
            )
            .is_empty());
        let mut o = Outputs::new(&d.schema, &d.bindings);
        d.op.tick(Instant::now() + Duration::from_millis(200), &mut o).unwrap();
        assert!(o.take().is_empty());
        assert_eq!((d.op.skipped, d.op.step), (1, 0));
        let mut o = Outputs::new(&d.schema, &d.bindings);
        d.op.tick(Instant::now(), &mut o).unwrap();
        assert_eq!(o.take().len(), 4, "episode, instruction, image_main, state");
        let bad = |k: &str| (k == "VIEWS").then(|| "3".to_string());
        assert!(Dispatcher::<ObservationSync>::new(&bad).err().unwrap().to_string().contains("VIEWS"));
    }
}
