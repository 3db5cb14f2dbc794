//! The trigger gate against its equations: latent score, end-effector and
//! joint-space indicators (gripper and joint changes start from a_{t-1}),
//! the variants, and the random gate's firing rate.

use unimpa_model::trigger::{chunk_motion, decide, latent_score, quantile, ActionSpace, GateVariant, Thresholds};
use unimpa_model::Rng;

const TH: Thresholds = Thresholds { eta_lat: 0.3, eta_p: 0.8, eta_r: 0.8, eta_g: 0.5, eta_q: 0.2 };

#[test]
fn latent_score_is_the_relative_displacement() {
    let f = [3.0, 4.0]; // |F| = 5
    let f_hat = [3.0, 5.5]; // |F_hat - F| = 1.5
    assert!((latent_score(&f_hat, &f, 0.0) - 0.3).abs() < 1e-6);
    assert!((latent_score(&f_hat, &f, 1.0) - 0.25).abs() < 1e-6);
    assert_eq!(latent_score(&f, &f, 1e-6), 0.0);
}

#[test]
fn end_effector_indicators_follow_the_chunk() {
    let s = ActionSpace::libero();
    // 7-d actions [dp(3), dr(3), g]; 3-step chunk.
    let prev = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
    let chunk = [
        0.1, 0.2, 0.2, 0.0, 0.0, 0.0, -1.0, //
        0.6, 0.6, 0.0, 0.0, 0.5, 0.0, -1.0, // |dp| = 0.849
        0.0, 0.0, 0.0, 0.0, 0.0, 0.3, 1.0, // gripper switch 2.0
    ];
    let m = chunk_motion(&s, &prev, &chunk, 7).unwrap();
    assert!((m.max_dp - 0.72f32.sqrt()).abs() < 1e-6);
    assert!((m.max_dr - 0.5).abs() < 1e-6);
    assert!((m.max_dg - 2.0).abs() < 1e-6);
    let d = decide(GateVariant::LatentAction, &TH, 0.1, &m, 0.0);
    assert!(d.m && d.b_p && !d.b_r && d.b_g);
    // The gripper switch between a_{t-1} and a_t counts too.
    let m0 = chunk_motion(&s, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], &chunk[..7], 7).unwrap();
    assert!((m0.max_dg - 2.0).abs() < 1e-6);
    // Meta-World's 4-d actions: no rotation part.
    let mw = chunk_motion(&ActionSpace::metaworld(), &[0.0, 0.0, 0.0, -1.0], &[0.5, 0.5, 0.5, -1.0], 4).unwrap();
    assert_eq!(mw.max_dr, 0.0);
    assert!((mw.max_dp - 0.75f32.sqrt()).abs() < 1e-6);
    assert!(chunk_motion(&s, &prev, &chunk, 4).is_err(), "a 4-d action cannot hold the LIBERO layout");
    assert!(chunk_motion(&s, &prev, &chunk[..10], 7).is_err());
}

#[test]
fn joint_space_gate_is_per_arm() {
    let s = ActionSpace::bimanual_joints();
    let prev = [0.0f32; 14];
    let mut a1 = [0.0f32; 14];
    a1[8] = 0.3; // right arm joint moves 0.3
    let mut a2 = a1;
    a2[6] = 1.0; // left gripper switches
    let chunk: Vec<f32> = [a1, a2].concat();
    let m = chunk_motion(&s, &prev, &chunk, 14).unwrap();
    assert_eq!(m.max_dq_arm, vec![0.0, 0.3]);
    assert_eq!(m.max_dg_arm, vec![1.0, 0.0]);
    let d = decide(GateVariant::ActionOnly, &TH, 0.0, &m, 0.0);
    assert_eq!((d.b_q_arm.clone(), d.b_g_arm.clone()), (vec![false, true], vec![true, false]));
    assert!(d.m);
    let still = chunk_motion(&s, &prev, &[0.0f32; 28], 14).unwrap();
    assert!(!decide(GateVariant::ActionOnly, &TH, 0.0, &still, 0.0).m);
}

#[test]
fn variants_use_only_their_evidence() {
    let s = ActionSpace::metaworld();
    let moving = chunk_motion(&s, &[0.0; 4], &[1.0, 0.0, 0.0, 0.0], 4).unwrap();
    let still = chunk_motion(&s, &[0.0; 4], &[0.0; 4], 4).unwrap();
    let (hi, lo) = (0.5, 0.1);
    assert!(decide(GateVariant::LatentAction, &TH, lo, &moving, 0.9).m);
    assert!(decide(GateVariant::LatentAction, &TH, hi, &still, 0.9).m);
    assert!(!decide(GateVariant::LatentAction, &TH, lo, &still, 0.9).m);
    assert!(!decide(GateVariant::LatentOnly, &TH, lo, &moving, 0.9).m);
    assert!(decide(GateVariant::LatentOnly, &TH, hi, &still, 0.9).m);
    assert!(!decide(GateVariant::ActionOnly, &TH, hi, &still, 0.9).m);
    assert!(decide(GateVariant::Dense, &TH, lo, &still, 0.9).m);
    // Random: fires at its rate, whatever the evidence.
    let mut rng = Rng::new(3);
    let n = 20_000;
    let fired = (0..n).filter(|_| decide(GateVariant::Random { rate: 0.3 }, &TH, hi, &moving, rng.uniform() as f32).m).count();
    let rate = fired as f64 / n as f64;
    assert!((rate - 0.3).abs() < 0.015, "{rate}");
}

#[test]
fn quantiles_interpolate() {
    let v = [4.0, 1.0, 3.0, 2.0, f32::NAN];
    assert_eq!(quantile(&v, 0.0), 1.0);
    assert_eq!(quantile(&v, 1.0), 4.0);
    assert!((quantile(&v, 0.5) - 2.5).abs() < 1e-6);
    assert!(quantile(&[], 0.5).is_nan());
}
