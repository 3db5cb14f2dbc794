//! A synthetic LeRobot dataset for tests of the vision stack: a bright
//! square moves over a dark background along a per-episode path, and the
//! state is its position (so an image encoder's features can be probed for
//! it). Two views: the square itself (`observation.images.main`) and its
//! mirror image (`observation.images.wrist`).

use crate::{DatasetWriter, Feature, Frame, FrameValue, Result};
use std::path::Path;

pub const VIEWS: [&str; 2] = ["observation.images.main", "observation.images.wrist"];

/// Square position (x, y) in [0, 1] at step `t` of episode `ep`.
pub fn position(ep: usize, t: usize, len: usize) -> (f32, f32) {
    let p = t as f32 / len.max(2).saturating_sub(1) as f32;
    let a = (ep as f32 * 0.7).sin() * 0.5 + 0.5;
    let b = (ep as f32 * 1.3).cos() * 0.5 + 0.5;
    (a + (1.0 - 2.0 * a) * p, b * (1.0 - p) + (1.0 - b) * p * 0.8)
}

fn render(x: f32, y: f32, size: usize, mirror: bool) -> Vec<u8> {
    let half = (size / 6).max(1) as isize;
    let cx = (x * (size - 1) as f32) as isize;
    let cy = (y * (size - 1) as f32) as isize;
    let mut img = vec![0u8; size * size * 3];
    for r in 0..size as isize {
        for c in 0..size as isize {
            let cc = if mirror { size as isize - 1 - c } else { c };
            let i = ((r as usize) * size + cc as usize) * 3;
            let inside = (r - cy).abs() <= half && (c - cx).abs() <= half;
            let bg = ((r + c) % 16) as u8 * 2;
            img[i] = if inside { 230 } else { bg };
            img[i + 1] = if inside { 200 } else { bg / 2 };
            img[i + 2] = if inside { 40 } else { 30 };
        }
    }
    img
}

/// Writes `episodes` episodes of `len` frames of `size` px images to `root`.
pub fn moving_square(root: &Path, episodes: usize, len: usize, size: usize) -> Result<()> {
    let mut features: Vec<(String, Feature)> = VIEWS.iter().map(|v| (v.to_string(), Feature::image(size, size))).collect();
    features.push(("observation.state".into(), Feature::vector(2, &["x", "y"])));
    features.push(("action".into(), Feature::vector(2, &["dx", "dy"])));
    let mut w = DatasetWriter::create(root, 10.0, Some("synthetic"), features)?;
    for ep in 0..episodes {
        for t in 0..len {
            let (x, y) = position(ep, t, len);
            let (nx, ny) = position(ep, t + 1, len);
            let mut f = Frame::new();
            for (v, key) in VIEWS.iter().enumerate() {
                f.insert(key.to_string(), FrameValue::Rgb { width: size, height: size, data: render(x, y, size, v == 1) });
            }
            f.insert("observation.state".into(), FrameValue::Floats(vec![x, y]));
            f.insert("action".into(), FrameValue::Floats(vec![nx - x, ny - y]));
            w.add_frame(&f, "follow the square")?;
        }
        w.save_episode()?;
    }
    w.finish()?;
    Ok(())
}
