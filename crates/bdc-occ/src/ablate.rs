//! `bdc-occ ablate` (issue 14): the accuracy side of the paper's comparisons as one command.
//!
//! Three studies, each a set of rows derived from one base config (single-frame or 4D, any
//! size), trained with the same data, schedule and seeds, and scored on the held-out split:
//! - `units` (paper Table "Break-down ablation", `tab:biocc_BDC_abl`): BDC-V0 (BiSRNet's unit),
//!   V1 (+ the per-channel weight branch's deeper main path), V2 (more 1×1 stages), V3 (both);
//! - `kernels` (Table "Kernel size ablation", `tab:biocc_kernel_abl`): the main path's kernel
//!   plan 3→1, 3→3, 1→1, 3→3→1. The paper's numbers are at V1 (its 3→1 row, 36.29, is V1's), so
//!   the rows are V1 units;
//! - `families` (Table 1, `tab:main`): the float FlashOcc and the five binarized families at
//!   the -B level (image neck full precision) and the -T level (image neck binarized).
//!
//! Every (row, seed) is its own training run (`OUT/runs/<row>/seed<k>`, resumable like any
//! run); its scores land in `OUT/evals/<row>-seed<k>.json` once it is evaluated, and a row whose
//! file exists is never rerun. Rows of several studies with the same network (V3 is the base's
//! BDC row, 3→1 at V1 is V1) share their runs. Seed `k` fixes the initialisation and the data
//! order, so every row sees the same samples in the same order: the comparisons are paired.
//! `OUT/results.json` and `OUT/results.md` are rewritten after each run.
use crate::eval::{evaluate_masked, ModelSource};
use crate::train::{train, LrSchedule, TrainOptions};
use anyhow::{anyhow, bail, Context, Result};
use bdc_data::occ3d::CLASS_NAMES;
use bdc_nn::net::config::Slot;
use bdc_nn::net::{Family, NetConfig};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Study {
    Units,
    Kernels,
    Families,
}

impl Study {
    /// `units`, `kernels`, `families`, `all`, or a comma list of them.
    pub fn parse_list(text: &str) -> Result<Vec<Study>> {
        let mut out = Vec::new();
        for part in text.split(',').map(str::trim) {
            match part {
                "units" => out.push(Study::Units),
                "kernels" => out.push(Study::Kernels),
                "families" => out.push(Study::Families),
                "all" => out.extend([Study::Units, Study::Kernels, Study::Families]),
                other => bail!("--study {other}: expected units, kernels, families or all"),
            }
        }
        out.sort();
        out.dedup();
        Ok(out)
    }

    pub fn name(self) -> &'static str {
        match self {
            Study::Units => "units",
            Study::Kernels => "kernels",
            Study::Families => "families",
        }
    }

    fn title(self) -> &'static str {
        match self {
            Study::Units => "Units: BDC V0–V3 (paper, break-down ablation)",
            Study::Kernels => "Kernels: the unit's main-path plan at V1 (paper, kernel size ablation)",
            Study::Families => "Families at -B and -T, and the float FlashOcc (paper, Table 1)",
        }
    }
}

/// One row of a study: what it is called, its network, and the paper's mIoU for it
/// (4D-stereo models on Occ3D-nuScenes val).
#[derive(Debug, Clone)]
pub struct Row {
    pub study: Study,
    pub label: String,
    /// The run's folder name. Rows that build the same network share one slug.
    pub slug: String,
    pub paper_miou: Option<f64>,
    pub config: NetConfig,
}

/// The BDC options of a base config, filled with the final unit's defaults (V3, N = 2).
fn base_bdc(base: &toml::Table) -> (String, Option<String>, i64) {
    let bdc = base.get("model").and_then(|m| m.get("bdc")).and_then(|b| b.as_table());
    let variant = bdc.and_then(|b| b.get("variant")).and_then(|v| v.as_str()).unwrap_or("V3").to_ascii_uppercase();
    let kernels = bdc.and_then(|b| b.get("kernels")).and_then(|v| v.as_str()).map(str::to_string);
    let n = bdc.and_then(|b| b.get("mul_biconv_n")).and_then(|v| v.as_integer()).unwrap_or(2);
    (variant, kernels, n)
}

/// The kernel plan a variant uses when none is given (`KernelPlan::default_for`).
fn default_kernels(variant: &str) -> &'static str {
    if variant == "V0" {
        "3"
    } else {
        "3->1"
    }
}

fn model_mut(t: &mut toml::Table) -> Result<&mut toml::Table> {
    t.get_mut("model").and_then(|m| m.as_table_mut()).ok_or_else(|| anyhow!("the base config has no [model] table"))
}

/// The base with every binarized place of it (and the image neck as `level` says) in `family`
/// (`None`: the float FlashOcc), and for BDC the unit options written out in full, so that rows
/// building the same network have equal configs.
fn derive(base: &toml::Table, name: &str, family: Option<Family>, binary_neck: bool, bdc: Option<(&str, &str, i64)>) -> Result<NetConfig> {
    let mut t = base.clone();
    t.insert("name".into(), toml::Value::String(name.into()));
    let model = model_mut(&mut t)?;
    for slot in Slot::ALL {
        let Some(table) = model.get_mut(slot.field()).and_then(|v| v.as_table_mut()) else { continue };
        let was_binary = table.get("type").and_then(|v| v.as_str()).is_some_and(|ty| slot.family(ty).ok().flatten().is_some());
        let binary = match slot {
            Slot::ImgNeck => binary_neck,
            // The image backbone stays as the base has it (binarized only in -S bases).
            _ => was_binary || slot != Slot::ImgBackbone,
        };
        let ty = if binary { slot.class_name(family) } else { slot.class_name(None) };
        table.insert("type".into(), toml::Value::String(ty));
    }
    model.remove("bdc");
    if let (Some(Family::Bdc), Some((variant, kernels, n))) = (family, bdc) {
        let mut b = toml::Table::new();
        b.insert("variant".into(), toml::Value::String(variant.into()));
        b.insert("kernels".into(), toml::Value::String(kernels.into()));
        b.insert("mul_biconv_n".into(), toml::Value::Integer(n));
        model.insert("bdc".into(), toml::Value::Table(b));
    }
    let text = toml::to_string(&t)?;
    NetConfig::from_toml_str(&text).with_context(|| format!("the {name} row derived from the base config"))
}

/// The base's binarized family (from its BEV backbone), `None` for a float base.
fn base_family(base: &NetConfig) -> Result<Option<Family>> {
    Ok(Slot::BevBackbone.family(&base.model.img_bev_encoder_backbone.kind)?)
}

/// The rows of `studies`, derived from `base` (its TOML text). Rows of different studies that
/// build the same network get the first one's slug.
pub fn rows(studies: &[Study], base_text: &str) -> Result<Vec<Row>> {
    let base: toml::Table = toml::from_str(base_text).context("the base config is not valid TOML")?;
    let base_cfg = NetConfig::from_toml_str(base_text).context("the base config")?;
    let binary_neck = Slot::ImgNeck.family(&base_cfg.model.img_neck.kind)?.is_some();
    let (variant, kernels, n) = base_bdc(&base);
    let mut out: Vec<Row> = Vec::new();
    let mut push = |study: Study, label: &str, slug: &str, paper: Option<f64>, cfg: NetConfig| {
        let slug = out.iter().find(|r| r.config.model == cfg.model).map_or_else(|| slug.to_string(), |r| r.slug.clone());
        out.push(Row { study, label: label.into(), slug, paper_miou: paper, config: cfg });
    };
    for &study in studies {
        match study {
            Study::Units | Study::Kernels if base_family(&base_cfg)? != Some(Family::Bdc) => {
                bail!(
                    "--study {}: the base config must be a BDC network (its BEV backbone is `{}`)",
                    study.name(),
                    base_cfg.model.img_bev_encoder_backbone.kind
                )
            }
            // Paper, break-down ablation: V0 34.51, V1 36.29, V2 35.43, V3 37.20.
            Study::Units => {
                for (v, paper) in [("V0", 34.51), ("V1", 36.29), ("V2", 35.43), ("V3", 37.20)] {
                    let slug = format!("bdc-{}", v.to_ascii_lowercase());
                    let cfg = derive(&base, &slug, Some(Family::Bdc), binary_neck, Some((v, default_kernels(v), n)))?;
                    push(study, &format!("BDC-{v}"), &slug, Some(paper), cfg);
                }
            }
            // Paper, kernel size ablation (at V1): 3→1 36.29, 3→3 33.01, 1→1 35.32, 3→3→1 33.37.
            Study::Kernels => {
                for (k, slug, paper) in [
                    ("3->1", "bdc-v1", 36.29),
                    ("3->3", "bdc-v1-k33", 33.01),
                    ("1->1", "bdc-v1-k11", 35.32),
                    ("3->3->1", "bdc-v1-k331", 33.37),
                ] {
                    let cfg = derive(&base, slug, Some(Family::Bdc), binary_neck, Some(("V1", k, n)))?;
                    push(study, &format!("V1 {}", k.replace("->", "→")), slug, Some(paper), cfg);
                }
            }
            // Paper, Table 1 (mIoU column): FlashOcc 37.84; -T / -B: ReActNet 31.29 / 33.32,
            // BBCU 31.39 / 32.27, BiMatting 30.58 / 31.32, BiSRNet 33.17 / 34.51, BDC 37.24 / 37.20.
            Study::Families => {
                let cfg = derive(&base, "flashocc", None, false, None)?;
                push(study, "FlashOcc (float)", "flashocc", Some(37.84), cfg);
                let bdc_kernels = kernels.clone().unwrap_or_else(|| default_kernels(&variant).to_string());
                for (family, t, b) in [
                    (Family::Bdc, 37.24, 37.20),
                    (Family::BiSRNet, 33.17, 34.51),
                    (Family::Bbcu, 31.39, 32.27),
                    (Family::ReActNet, 31.29, 33.32),
                    (Family::BiMatting, 30.58, 31.32),
                ] {
                    for (level, neck, paper) in [("T", true, t), ("B", false, b)] {
                        let label = format!("{}-{level}", family.name());
                        let slug = label.to_ascii_lowercase();
                        let opts = (family == Family::Bdc).then_some((variant.as_str(), bdc_kernels.as_str(), n));
                        let cfg = derive(&base, &slug, Some(family), neck, opts)?;
                        push(study, &label, &slug, Some(paper), cfg);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Everything that makes two runs of a row comparable; kept in `OUT/study.json` and checked
/// when a study is continued.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct StudySettings {
    base_config: String,
    data: PathBuf,
    epochs: usize,
    budget_seconds: Option<f64>,
    batch: usize,
    lr: f64,
}

pub struct AblateOptions {
    pub studies: Vec<Study>,
    pub data: PathBuf,
    pub out: PathBuf,
    pub seeds: usize,
    pub epochs: usize,
    /// Train every run for this many seconds (to the end of the epoch past it) instead of a
    /// fixed number of epochs; `epochs` then only bounds it.
    pub budget_seconds: Option<f64>,
    /// The base config's TOML text.
    pub base_config: String,
    /// Row configs to use instead of the derived ones, as `DIR/<row>.toml`.
    pub configs_from: Option<PathBuf>,
    pub batch: usize,
    pub lr: f64,
    pub rayiou: bool,
    pub quiet: bool,
    /// Fault injection for tests: counts the study's filesystem steps, its runs' included,
    /// and may fail one (`run_dir::Faults`).
    #[doc(hidden)]
    pub faults: crate::run_dir::Faults,
}

const SETTINGS: &str = "study.json";

/// The scores of one (row, seed) run, as `eval --json` writes them plus the seed.
type Scores = Value;

pub fn run(o: &AblateOptions) -> Result<Value> {
    if o.seeds == 0 || o.seeds > 100 {
        bail!("--seeds {}: expected 1 to 100", o.seeds);
    }
    let mut rows = rows(&o.studies, &o.base_config)?;
    if let Some(dir) = &o.configs_from {
        if !dir.is_dir() {
            bail!("--configs-from {}: no such folder", dir.display());
        }
        for r in &mut rows {
            let p = dir.join(format!("{}.toml", r.slug));
            if p.is_file() {
                let mut cfg = NetConfig::from_file(&p)?;
                cfg.name = r.slug.clone();
                r.config = cfg;
            }
        }
    }
    let settings = StudySettings {
        base_config: o.base_config.clone(),
        data: o.data.canonicalize().with_context(|| format!("--data {}", o.data.display()))?,
        epochs: o.epochs,
        budget_seconds: o.budget_seconds,
        batch: o.batch,
        lr: o.lr,
    };
    prepare_out(&o.out, &settings, &o.faults)?;
    // Params/OPs of every row, before anything trains (this also builds each network once, so a
    // row that cannot be built stops the study now rather than hours in).
    let mut cost = BTreeMap::new();
    for r in &rows {
        if !cost.contains_key(&r.slug) {
            let c = crate::cost::report(&r.config).with_context(|| format!("row {}", r.label))?.total();
            let (pp, po) = c.paper();
            let (tp, to) = c.true_cost();
            cost.insert(r.slug.clone(), json!({"params_m": pp, "ops_g": po, "true_params_m": tp, "true_ops_g": to}));
        }
    }
    for dir in ["configs", "runs", "evals"] {
        std::fs::create_dir_all(o.out.join(dir)).with_context(|| format!("cannot create {}", o.out.join(dir).display()))?;
    }
    // One run per distinct network and seed.
    let mut jobs: Vec<(String, u64)> = Vec::new();
    for r in &rows {
        let path = o.out.join("configs").join(format!("{}.toml", r.slug));
        let text = toml::to_string(&r.config)?;
        match std::fs::read_to_string(&path) {
            Ok(existing) if NetConfig::from_toml_str(&existing).map(|c| c.model != r.config.model).unwrap_or(true) => {
                bail!("{} holds another network than this study's {} row; use another --out", path.display(), r.label)
            }
            Ok(_) => {}
            Err(_) => crate::run_dir::replace_file_with(&path, text.as_bytes(), &o.faults)?,
        }
        for seed in 0..o.seeds as u64 {
            if !jobs.contains(&(r.slug.clone(), seed)) {
                jobs.push((r.slug.clone(), seed));
            }
        }
    }
    let eval_path = |slug: &str, seed: u64| o.out.join("evals").join(format!("{slug}-seed{seed}.json"));
    let pending: Vec<&(String, u64)> = jobs.iter().filter(|(s, k)| !eval_path(s, *k).is_file()).collect();
    let train_samples = bdc_data::nuscenes::NuScenes::open(&o.data, &bdc_data::nuscenes::NuScenes::detect_version(&o.data)?)?
        .split_samples("train", None)?
        .len();
    let per_epoch = train_samples.div_ceil(o.batch);
    let per_run = o.epochs * per_epoch;
    let bar = if o.quiet {
        indicatif::ProgressBar::hidden()
    } else if o.budget_seconds.is_some() {
        indicatif::ProgressBar::new(pending.len() as u64)
    } else {
        indicatif::ProgressBar::new((pending.len() * per_run) as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("ablate {bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]").expect("template"),
    );
    if !o.quiet {
        crate::say!(
            "{} rows, {} distinct networks × {} seeds = {} runs ({} done); {}",
            rows.len(),
            cost.len(),
            o.seeds,
            jobs.len(),
            jobs.len() - pending.len(),
            match o.budget_seconds {
                Some(s) => format!("{s:.0} s of training each"),
                None => format!("{} epochs ({per_run} iterations) each", o.epochs),
            }
        );
    }
    let mut scores: BTreeMap<(String, u64), Scores> = BTreeMap::new();
    for (slug, seed) in &jobs {
        if let Ok(text) = std::fs::read_to_string(eval_path(slug, *seed)) {
            scores.insert(
                (slug.clone(), *seed),
                serde_json::from_str(&text).with_context(|| format!("{}", eval_path(slug, *seed).display()))?,
            );
        }
    }
    for (slug, seed) in pending {
        bar.set_message(format!("{slug} seed {seed}"));
        let run = o.out.join("runs").join(slug).join(format!("seed{seed}"));
        let trained = run.with_extension("trained");
        let started = std::time::Instant::now();
        if !trained.is_file() {
            let config = o.out.join("configs").join(format!("{slug}.toml"));
            let mut t = TrainOptions::new(config, o.data.clone(), run.clone());
            t.epochs = o.epochs;
            t.batch = o.batch;
            t.lr = o.lr;
            t.warmup_iters = 20;
            t.seed = *seed;
            t.ema_init_updates = 0;
            t.lr_schedule = if o.budget_seconds.is_some() { LrSchedule::Step } else { LrSchedule::Cosine };
            t.max_seconds = o.budget_seconds;
            t.quiet = true;
            t.faults = o.faults.clone();
            if o.budget_seconds.is_none() {
                t.progress = Some(bar.clone());
            }
            t.resume = run.join(crate::run_dir::CONFIG).is_file();
            if t.resume {
                // Iterations of the epochs already committed count as done.
                if let (Ok(Some((done, _))), None) = (crate::run_dir::RunDir::new(&run).latest(), o.budget_seconds) {
                    bar.inc((done * per_epoch) as u64);
                }
                t.config = None;
            }
            train(&t).with_context(|| format!("training {slug} seed {seed} in {}", run.display()))?;
            crate::run_dir::replace_file_with(&trained, format!("{:.1}\n", started.elapsed().as_secs_f64()).as_bytes(), &o.faults)?;
        }
        let r = evaluate_masked(&ModelSource::run(&run, true)?, &o.data, "val", None, true, o.rayiou)
            .with_context(|| format!("evaluating {slug} seed {seed}"))?;
        let mut v = r.to_json();
        v["seed"] = json!(seed);
        v["row"] = json!(slug);
        v["train_seconds"] = json!(std::fs::read_to_string(&trained).ok().and_then(|s| s.trim().parse::<f64>().ok()));
        crate::run_dir::replace_file_with(&eval_path(slug, *seed), serde_json::to_string_pretty(&v)?.as_bytes(), &o.faults)?;
        scores.insert((slug.clone(), *seed), v);
        if o.budget_seconds.is_some() {
            bar.inc(1);
        }
        write_results(o, &rows, &cost, &scores)?;
    }
    bar.finish_and_clear();
    let results = write_results(o, &rows, &cost, &scores)?;
    if !o.quiet {
        crate::say!("{}\n{}", o.out.join("results.md").display(), o.out.join("results.json").display());
    }
    Ok(results)
}

/// A new study folder, or one this study may continue (same settings); anything else is refused.
fn prepare_out(out: &Path, settings: &StudySettings, faults: &crate::run_dir::Faults) -> Result<()> {
    let path = out.join(SETTINGS);
    if path.is_file() {
        let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let old: StudySettings = serde_json::from_str(&text).with_context(|| format!("{} is not a study's settings", path.display()))?;
        if &old != settings {
            let mut diff = Vec::new();
            if old.base_config != settings.base_config {
                diff.push("the base config".to_string());
            }
            if old.data != settings.data {
                diff.push(format!("--data (was {})", old.data.display()));
            }
            if old.epochs != settings.epochs {
                diff.push(format!("--epochs (was {})", old.epochs));
            }
            if old.budget_seconds != settings.budget_seconds {
                diff.push(format!("--budget-seconds (was {:?})", old.budget_seconds));
            }
            if old.batch != settings.batch {
                diff.push(format!("--batch (was {})", old.batch));
            }
            if old.lr != settings.lr {
                diff.push(format!("--lr (was {})", old.lr));
            }
            bail!("{} holds a study with other settings: {}; use another --out", out.display(), diff.join(", "));
        }
        return Ok(());
    }
    // A study whose creation was cut short holds at most the temporary file of its settings.
    let tmp = path.with_extension("tmp");
    if out.exists() {
        for e in std::fs::read_dir(out).with_context(|| format!("cannot read {}", out.display()))? {
            let e = e.with_context(|| format!("cannot read {}", out.display()))?;
            if e.path() != tmp {
                bail!("{} is not empty and holds no study ({SETTINGS} is missing); choose another --out", out.display());
            }
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::run_dir::replace_file_with(&path, serde_json::to_string_pretty(settings)?.as_bytes(), faults)
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    (mean, (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0)).sqrt())
}

/// A paired comparison of two rows over the seeds both have: `a − b` per seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Paired {
    pub diffs: Vec<f64>,
    pub mean: f64,
    pub sd: f64,
    /// Whether the two-sided 95 % interval of the mean difference excludes 0 (|mean| > t·sd/√n,
    /// Student's t with n − 1 degrees of freedom; at least two seeds): the difference is larger
    /// than the seed-to-seed spread of the differences can explain.
    pub exceeds_spread: bool,
}

/// Student's t, two-sided 95 %, for `dof` degrees of freedom (1.96 beyond 30).
pub fn t95(dof: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101,
        2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match dof {
        0 => f64::INFINITY,
        d if d <= 30 => T[d - 1],
        _ => 1.96,
    }
}

pub fn paired(a: &[(u64, f64)], b: &[(u64, f64)]) -> Option<Paired> {
    let diffs: Vec<f64> = a.iter().filter_map(|(s, x)| b.iter().find(|(t, _)| t == s).map(|(_, y)| x - y)).collect();
    if diffs.is_empty() {
        return None;
    }
    let (mean, sd) = mean_sd(&diffs);
    let se = sd / (diffs.len() as f64).sqrt();
    let exceeds_spread = diffs.len() >= 2 && mean.abs() > t95(diffs.len() - 1) * se && mean != 0.0;
    Some(Paired { diffs, mean, sd, exceeds_spread })
}

/// The plain sentence for a pair ordered as the paper has it (`a` above `b` there).
pub fn verdict(a: &str, b: &str, paper_gap: f64, p: &Paired) -> String {
    let n = p.diffs.len();
    let agree = p.diffs.iter().filter(|d| **d > 0.0).count();
    let order = if p.mean > 0.0 {
        "holds"
    } else if p.mean < 0.0 {
        "reversed"
    } else {
        "tied"
    };
    let signal = if n < 2 {
        "one seed: no spread to judge it by".to_string()
    } else if p.exceeds_spread {
        format!(
            "the difference exceeds the seed-to-seed spread (its 95 % interval ±{:.2} excludes 0)",
            t95(n - 1) * p.sd / (n as f64).sqrt()
        )
    } else {
        format!("within the seed-to-seed spread (its 95 % interval ±{:.2} includes 0)", t95(n - 1) * p.sd / (n as f64).sqrt())
    };
    format!(
        "{a} vs {b}: paper {paper_gap:+.2}; here {:+.2} ± {:.2} over {n} seeds ({agree}/{n} with {a} ahead): {order}, {signal}",
        p.mean, p.sd
    )
}

fn metric(v: &Scores, key: &str) -> Option<f64> {
    v.get(key).and_then(|x| x.as_f64()).filter(|x| x.is_finite())
}

fn write_results(
    o: &AblateOptions,
    rows: &[Row],
    cost: &BTreeMap<String, Value>,
    scores: &BTreeMap<(String, u64), Scores>,
) -> Result<Value> {
    let seeds_of = |slug: &str, key: &str| -> Vec<(u64, f64)> {
        (0..o.seeds as u64).filter_map(|s| scores.get(&(slug.to_string(), s)).and_then(|v| metric(v, key)).map(|x| (s, x))).collect()
    };
    let mut studies = Vec::new();
    let mut md = String::new();
    md.push_str("# Ablation results (`bdc-occ ablate`)\n\n");
    md.push_str(&format!(
        "Data `{}`; {} seed(s); {}; batch {}, AdamW lr {} ({} schedule), EMA from 0; scores on the held-out split (camera-masked mIoU{}). Paper: the 4D-stereo models on Occ3D-nuScenes.\n\n",
        o.data.display(),
        o.seeds,
        o.budget_seconds.map_or_else(|| format!("{} epochs per run", o.epochs), |s| format!("{s:.0} s of training per run")),
        o.batch,
        o.lr,
        if o.budget_seconds.is_some() { "constant" } else { "cosine" },
        if o.rayiou { ", RayIoU" } else { "" }
    ));
    for study in [Study::Units, Study::Kernels, Study::Families] {
        let rs: Vec<&Row> = rows.iter().filter(|r| r.study == study).collect();
        if rs.is_empty() {
            continue;
        }
        md.push_str(&format!("## {}\n\n", study.title()));
        md.push_str(
            "| row | paper mIoU | Params (M) | OPs (G) | mIoU | objects | RayIoU | per seed |\n|---|---:|---:|---:|---:|---:|---:|---|\n",
        );
        let mut jrows = Vec::new();
        for r in &rs {
            let m = seeds_of(&r.slug, "mIoU");
            let vals: Vec<f64> = m.iter().map(|x| x.1).collect();
            let stat = |key: &str| {
                let v: Vec<f64> = seeds_of(&r.slug, key).iter().map(|x| x.1).collect();
                (!v.is_empty()).then(|| mean_sd(&v))
            };
            let fmt = |s: Option<(f64, f64)>| s.map_or("–".to_string(), |(m, sd)| format!("{m:.2} ± {sd:.2}"));
            let c = &cost[&r.slug];
            md.push_str(&format!(
                "| {} | {} | {:.2} | {:.2} | {} | {} | {} | {} |\n",
                r.label,
                r.paper_miou.map_or("–".into(), |p| format!("{p:.2}")),
                c["params_m"].as_f64().unwrap_or(f64::NAN),
                c["ops_g"].as_f64().unwrap_or(f64::NAN),
                fmt((!vals.is_empty()).then(|| mean_sd(&vals))),
                fmt(stat("objects_mIoU")),
                fmt(stat("RayIoU")),
                m.iter().map(|(s, x)| format!("s{s} {x:.2}")).collect::<Vec<_>>().join(", ")
            ));
            let per_class: serde_json::Map<String, Value> = CLASS_NAMES
                .iter()
                .take(17)
                .map(|name| {
                    let v: Vec<f64> = (0..o.seeds as u64)
                        .filter_map(|s| scores.get(&(r.slug.clone(), s)))
                        .filter_map(|v| v["per_class_iou"][*name].as_f64())
                        .collect();
                    (name.to_string(), if v.is_empty() { Value::Null } else { json!(mean_sd(&v).0) })
                })
                .collect();
            jrows.push(json!({
                "row": r.label, "slug": r.slug, "paper_mIoU": r.paper_miou, "cost": c,
                "seeds": m.iter().map(|x| x.0).collect::<Vec<_>>(),
                "mIoU_per_seed": vals,
                "mIoU": (!vals.is_empty()).then(|| mean_sd(&vals).0), "mIoU_sd": (!vals.is_empty()).then(|| mean_sd(&vals).1),
                "objects_mIoU": stat("objects_mIoU").map(|s| s.0), "RayIoU": stat("RayIoU").map(|s| s.0),
                "per_class_iou_mean": per_class,
            }));
        }
        // Per-class means.
        md.push_str("\nPer-class IoU (mean over seeds):\n\n| row |");
        for name in CLASS_NAMES.iter().take(17) {
            md.push_str(&format!(" {} |", short(name)));
        }
        md.push_str("\n|---|");
        md.push_str(&"---:|".repeat(17));
        md.push('\n');
        for j in &jrows {
            md.push_str(&format!("| {} |", j["row"].as_str().unwrap_or("")));
            for name in CLASS_NAMES.iter().take(17) {
                md.push_str(&j["per_class_iou_mean"][*name].as_f64().map_or(" – |".to_string(), |v| format!(" {v:.1} |")));
            }
            md.push('\n');
        }
        // The paper's ordering, pair by adjacent pair.
        let mut ordered: Vec<&Row> = rs.iter().copied().filter(|r| r.paper_miou.is_some()).collect();
        ordered.dedup_by(|a, b| a.slug == b.slug);
        ordered.sort_by(|a, b| b.paper_miou.partial_cmp(&a.paper_miou).unwrap_or(std::cmp::Ordering::Equal));
        md.push_str("\nThe paper's ordering, adjacent pairs (paired over seeds):\n\n");
        let mut pairs = Vec::new();
        for w in ordered.windows(2) {
            let (a, b) = (w[0], w[1]);
            let gap = a.paper_miou.unwrap_or(0.0) - b.paper_miou.unwrap_or(0.0);
            match paired(&seeds_of(&a.slug, "mIoU"), &seeds_of(&b.slug, "mIoU")) {
                Some(p) => {
                    md.push_str(&format!("- {}\n", verdict(&a.label, &b.label, gap, &p)));
                    pairs.push(json!({"a": a.label, "b": b.label, "paper_gap": gap, "diffs": p.diffs, "mean": p.mean, "sd": p.sd, "exceeds_spread": p.exceeds_spread, "holds": p.mean > 0.0}));
                }
                None => md.push_str(&format!("- {} vs {}: not run yet\n", a.label, b.label)),
            }
        }
        // Table 1's claims: BDC ahead of every other family at its level, BDC-T within 1.6 %
        // (relative) of the float FlashOcc (37.24 against 37.84).
        let mut claims = Vec::new();
        if study == Study::Families {
            md.push_str("\nThe paper's claims (Table 1), paired over seeds:\n\n");
            let find = |label: &str| rs.iter().find(|r| r.label == label);
            for level in ["T", "B"] {
                let Some(bdc) = find(&format!("BDC-{level}")) else { continue };
                for other in ["BiSRNet", "BBCU", "ReActNet", "BiMatting"] {
                    let Some(o) = find(&format!("{other}-{level}")) else { continue };
                    let gap = bdc.paper_miou.unwrap_or(0.0) - o.paper_miou.unwrap_or(0.0);
                    if let Some(p) = paired(&seeds_of(&bdc.slug, "mIoU"), &seeds_of(&o.slug, "mIoU")) {
                        md.push_str(&format!("- {}\n", verdict(&bdc.label, &o.label, gap, &p)));
                        claims.push(json!({"a": bdc.label, "b": o.label, "paper_gap": gap, "mean": p.mean, "sd": p.sd, "exceeds_spread": p.exceeds_spread, "holds": p.mean > 0.0}));
                    }
                }
            }
            if let (Some(t), Some(f)) = (find("BDC-T"), find("FlashOcc (float)")) {
                let (mt, mf): (Vec<f64>, Vec<f64>) =
                    (seeds_of(&t.slug, "mIoU").iter().map(|x| x.1).collect(), seeds_of(&f.slug, "mIoU").iter().map(|x| x.1).collect());
                if !mt.is_empty() && !mf.is_empty() {
                    let rel = 100.0 * (mean_sd(&mf).0 - mean_sd(&mt).0) / mean_sd(&mf).0;
                    md.push_str(&format!(
                        "- BDC-T against the float FlashOcc: paper 1.59 % below (37.24 vs 37.84); here {:.1} % {} ({:.2} vs {:.2})\n",
                        rel.abs(),
                        if rel >= 0.0 { "below" } else { "above" },
                        mean_sd(&mt).0,
                        mean_sd(&mf).0
                    ));
                    claims.push(json!({"bdc_t_below_flashocc_percent": rel}));
                }
            }
        }
        md.push('\n');
        studies.push(json!({"study": study.name(), "rows": jrows, "pairs": pairs, "claims": claims}));
    }
    let v = json!({
        "data": o.data, "seeds": o.seeds, "epochs": o.epochs, "budget_seconds": o.budget_seconds, "batch": o.batch, "lr": o.lr,
        "studies": studies,
        "runs": scores.len(),
    });
    crate::run_dir::replace_file(&o.out.join("results.json"), serde_json::to_string_pretty(&v)?.as_bytes())?;
    crate::run_dir::replace_file(&o.out.join("results.md"), md.as_bytes())?;
    Ok(v)
}

/// A column heading for a class.
fn short(name: &str) -> String {
    match name {
        "construction_vehicle" => "const. veh.".into(),
        "driveable_surface" => "drive. surf.".into(),
        "traffic_cone" => "t. cone".into(),
        n => n.replace('_', " "),
    }
}
