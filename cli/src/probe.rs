//! `unimpa model probe`: a run's privileged head on another dataset (a held-out seed);
//! the computation is `policy_trainer::probe`, this prints its table and writes its JSON.

use anyhow::Context;
use candle_core::Device;
use std::path::Path;
use unimpa_model::run::load_run;

pub fn probe(run: &Path, data: &Path, every: usize, batch: usize, json: Option<&Path>) -> anyhow::Result<()> {
    let lr = load_run(run, &Device::Cpu)?;
    let ds = unimpa_datasets::LeRobotDataset::open(data)?;
    let r = policy_trainer::probe::probe(&lr, &ds, every, batch)?;
    let pd = r.dims.len();
    println!(
        "privileged head of {} (step {}) on {} ({} frames, every {every}); '{}' dims {:?}",
        run.display(),
        r.step,
        data.display(),
        r.all.frames,
        r.feature,
        r.dims
    );
    println!("RMSE per value in the feature's units (in brackets: the training mean as the prediction)");
    let head: Vec<String> = r.dims.iter().map(|i| format!("[{i}]")).collect();
    println!("| task | frames | {} | mean 3-D error per triple |", head.join(" | "));
    println!("|---|---:|{}---:|", "---:|".repeat(pd));
    for (t, e) in r.tasks.iter().map(|(t, e)| (t.as_str(), e)).chain([("all", &r.all)]) {
        let cells: Vec<String> = (0..pd).map(|i| format!("{:.4} ({:.4})", e.rmse[i], e.rmse_train_mean[i])).collect();
        let dist: Vec<String> = e.position_error.iter().map(|x| format!("{x:.4}")).collect();
        println!("| {t} | {} | {} | {} |", e.frames, cells.join(" | "), dist.join(", "));
    }
    if let Some(j) = json {
        let mut v = serde_json::to_value(&r)?;
        v["run"] = run.display().to_string().into();
        v["data"] = data.display().to_string().into();
        std::fs::write(j, serde_json::to_string_pretty(&v)?).with_context(|| format!("--json {}", j.display()))?;
    }
    Ok(())
}
