//! The per-frame feature cache: contents equal the encoder's output, a rerun
//! resumes (finished episodes are not recomputed), and truncated or altered
//! files are refused by name.

use std::path::PathBuf;
use unimpa_datasets::{synthetic, LeRobotDataset};
use vjepa_encoder::cache::{build, FeatureCache};
use vjepa_encoder::FrozenEncoder;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/tiny_a_seed1")
}

#[test]
fn cache_holds_the_encoder_features_resumes_and_refuses_damage() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    synthetic::moving_square(&root, 3, 5, 24).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let enc = FrozenEncoder::load(&fixture(), None, 4).unwrap();
    let views: Vec<String> = synthetic::VIEWS.iter().map(|s| s.to_string()).collect();
    let dir = build(&ds, &enc, &fixture(), &views, 2).unwrap();
    let c = FeatureCache::open(&dir).unwrap();
    assert_eq!((c.meta.frames, c.meta.views.len(), c.meta.tokens, c.meta.dim), (15, 2, 4, 64));
    // Frame 7 = both views of it, encoded alone.
    let imgs: Vec<_> = views.iter().map(|v| ds.image(v, 7).unwrap()).collect();
    let refs: Vec<(usize, usize, &[u8])> = imgs.iter().map(|(w, h, b)| (*w, *h, b.as_slice())).collect();
    let want = enc.encode_rgb8(&refs).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let got = c.frame(7).unwrap();
    let diff = want.iter().zip(got).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "cached features differ from the encoder by {diff}");
    assert!(c.frame(15).is_none());
    assert_eq!(c.view(7, 1).unwrap(), &got[4 * 64..]);
    assert!(c.view(7, 2).is_none());
    assert!(FeatureCache::open_for(&root, None).is_ok());

    // Resume: drop the last episode's index line and file; a rerun redoes only it.
    let index = dir.join("index.jsonl");
    let text = std::fs::read_to_string(&index).unwrap();
    let kept: Vec<&str> = text.lines().take(2).collect();
    std::fs::write(&index, kept.join("\n") + "\n").unwrap();
    std::fs::remove_file(dir.join("episode_000002.safetensors")).unwrap();
    let e = FeatureCache::open(&dir).err().unwrap().to_string();
    assert!(e.contains("incomplete cache"), "{e}");
    let first = dir.join("episode_000000.safetensors");
    let t0 = std::fs::metadata(&first).unwrap().modified().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(20));
    build(&ds, &enc, &fixture(), &views, 2).unwrap();
    assert_eq!(std::fs::metadata(&first).unwrap().modified().unwrap(), t0, "a finished episode was recomputed");
    let c2 = FeatureCache::open(&dir).unwrap();
    assert_eq!(c2.frame(14), c.frame(14));

    // A truncated episode file and an altered one are refused by name.
    let f = dir.join("episode_000001.safetensors");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() - 40]).unwrap();
    let e = FeatureCache::open(&dir).err().unwrap().to_string();
    assert!(e.contains("episode_000001.safetensors"), "{e}");
    let mut altered = bytes.clone();
    let n = altered.len();
    altered[n - 2] ^= 0x40;
    std::fs::write(&f, &altered).unwrap();
    let e = FeatureCache::open(&dir).err().unwrap().to_string();
    assert!(e.contains("checksum"), "{e}");
}
