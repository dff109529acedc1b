//! The pipeline stages, one module each, and the runner that decides which are stale.
//!
//! A stage is fresh when its manifest's fingerprint (its configuration keys, its input files,
//! its upstream stages' fingerprints and the tool version) matches; `run` redoes only stale
//! or missing stages unless told otherwise.

pub mod dg;
pub mod frontend;
pub mod ingest;
pub mod iso;
pub mod report;

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::config::LoadedConfig;
use crate::workspace::{Dependencies, StageState, Workspace, IMAGE_STAGES, STAGES};

/// What a stage produced: artifacts (for the manifest) and its report.
pub struct StageOutput {
    pub artifacts: BTreeMap<String, String>,
    pub report: serde_json::Value,
    pub skipped: bool,
}

/// Shared context of a run.
pub struct Ctx<'a> {
    pub cfg: &'a LoadedConfig,
    pub ws: Workspace,
    pub quiet: bool,
}

/// Which stages to run.
#[derive(Clone, Debug, Default)]
pub struct Selection {
    pub only: Option<String>,
    pub from: Option<String>,
    pub until: Option<String>,
    pub force: bool,
}

fn stage_index(name: &str) -> Result<usize> {
    STAGES
        .iter()
        .position(|s| *s == name)
        .with_context(|| format!("unknown stage `{name}`: expected one of {}", STAGES.join(", ")))
}

impl Ctx<'_> {
    pub fn has_images(&self) -> bool {
        self.cfg.config.input.images.is_some()
    }

    /// Dependencies of every stage from the current configuration and inputs.
    pub fn dependencies(&self) -> Result<BTreeMap<&'static str, Dependencies>> {
        let c = &self.cfg.config;
        let mut all: BTreeMap<&'static str, Dependencies> = BTreeMap::new();
        let mut fp: BTreeMap<&'static str, String> = BTreeMap::new();
        for &stage in STAGES.iter() {
            let mut d = Dependencies::default();
            let up = |d: &mut Dependencies, names: &[&'static str]| {
                for n in names {
                    d.upstream.insert(n.to_string(), fp[n].clone());
                }
            };
            match stage {
                "ingest" => {
                    d.config_value("input.images", &c.input.images);
                    d.config_value("input.pos", &c.input.pos);
                    d.config_value("pos_format", &c.pos_format);
                    d.config_value("camera", &c.camera);
                    d.config_value("frames", &c.frames);
                    if c.input.pos != ingest::POS_FROM_EXIF {
                        let pos = self.cfg.resolve(&c.input.pos);
                        d.input_file(&pos).with_context(|| format!("reading POS file {}", pos.display()))?;
                    }
                    if let Some(dir) = &c.input.images {
                        d.frame_files(&self.cfg.resolve(dir))?;
                    }
                    if let Some(p) = &c.input.control {
                        let p = self.cfg.resolve(p);
                        d.input_file(&p).with_context(|| format!("reading control file {}", p.display()))?;
                    }
                    for p in &c.input.observations {
                        let p = self.cfg.resolve(p);
                        let files =
                            if p.is_dir() { vec![p.join("images.txt"), p.join("points3D.txt")] } else { vec![p] };
                        for f in files {
                            d.input_file(&f).with_context(|| format!("reading observation file {}", f.display()))?;
                        }
                    }
                }
                "features" => {
                    d.config_value("features", &c.features);
                    d.config_value("frames.on_unreadable", &c.frames.on_unreadable);
                    up(&mut d, &["ingest"]);
                }
                "pairs" => {
                    d.config_value("pairs", &c.pairs);
                    d.config_value("mounting.lever_arm_m", &c.mounting.lever_arm_m);
                    d.config_value("mounting.boresight_deg", &c.mounting.boresight_deg);
                    d.config_value("mounting.detect_turn", &c.mounting.detect_turn);
                    // The probe's unguided matching (mount turn, terrain height).
                    d.config_value("matching", &c.matching);
                    up(&mut d, &["ingest", "features"]);
                }
                "matches" => {
                    d.config_value("matching", &c.matching);
                    // The POS accuracy sizes the coarse search.
                    d.config_value("sigma.pos_position_m", &c.sigma.pos_position_m);
                    d.config_value("sigma.pos_attitude_arcsec", &c.sigma.pos_attitude_arcsec);
                    d.config_value("mounting.boresight_sigma_arcsec", &c.mounting.boresight_sigma_arcsec);
                    up(&mut d, &["features", "pairs"]);
                }
                "tracks" => {
                    d.config_value("tracks", &c.tracks);
                    up(&mut d, &["features", "matches"]);
                }
                "dg" => {
                    d.config_value("camera", &c.camera);
                    d.config_value("sigma", &c.sigma);
                    d.config_value("mounting.lever_arm_m", &c.mounting.lever_arm_m);
                    d.config_value("mounting.boresight_deg", &c.mounting.boresight_deg);
                    d.config_value("dg", &c.dg);
                    d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
                    // With frames, the nominal mounting comes from the pairs stage's priors
                    // (upstream of tracks).
                    up(&mut d, &["ingest", "tracks"]);
                }
                "iso" => {
                    d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
                    // The terrain range screens the start points of frame tie points.
                    d.config_value("frames.terrain_height_m", &c.frames.terrain_height_m);
                    d.config_value("frames.height_range_m", &c.frames.height_range_m);
                    d.config_value("camera", &c.camera);
                    d.config_value("sigma", &c.sigma);
                    d.config_value("mounting", &c.mounting);
                    d.config_value("iso", &c.iso);
                    d.config_value("dg", &c.dg);
                    up(&mut d, &["ingest", "tracks"]);
                }
                "report" => up(&mut d, &["ingest", "dg", "iso"]),
                _ => unreachable!("stage list"),
            }
            fp.insert(stage, d.fingerprint(stage));
            all.insert(stage, d);
        }
        Ok(all)
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct StageRun {
    pub stage: String,
    pub action: String,
    pub seconds: f64,
}

/// Runs the pipeline: stale stages in the selection, in order.
pub fn run(ctx: &Ctx, sel: &Selection) -> Result<Vec<StageRun>> {
    guard_inputs(ctx)?;
    let (lo, hi) = match (&sel.only, &sel.from, &sel.until) {
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) => {
            bail!("--only cannot be combined with --from or --until")
        }
        (Some(o), _, _) => {
            let i = stage_index(o)?;
            (i, i)
        }
        (None, f, u) => (
            f.as_deref().map(stage_index).transpose()?.unwrap_or(0),
            u.as_deref().map(stage_index).transpose()?.unwrap_or(STAGES.len() - 1),
        ),
    };
    if lo > hi {
        bail!("--from {} comes after --until {}", STAGES[lo], STAGES[hi]);
    }
    let deps = ctx.dependencies()?;
    let bar = crate::progress::stage_bar(ctx.quiet, (hi - lo + 1) as u64);
    let mut runs = Vec::new();
    for (i, &stage) in STAGES.iter().enumerate() {
        if i < lo || i > hi {
            continue;
        }
        bar.set_message(stage);
        let d = deps[stage].clone();
        let state = ctx.ws.state(stage, &d);
        let forced = sel.force || sel.only.is_some();
        if state == StageState::Fresh && !forced {
            runs.push(StageRun { stage: stage.into(), action: "fresh".into(), seconds: 0.0 });
            bar.inc(1);
            continue;
        }
        // Upstream stages must be complete and fresh.
        for up in d.upstream.keys() {
            let ud = &deps[up.as_str()];
            if ctx.ws.state(up, ud) != StageState::Fresh {
                bail!("stage `{stage}` needs stage `{up}`, which is not complete and fresh: run `isopipe run --from {up}` first (or without --only)");
            }
        }
        let t0 = Instant::now();
        ctx.ws.begin_stage(stage).with_context(|| format!("preparing {}", ctx.ws.stage_dir(stage).display()))?;
        let out = match stage {
            "ingest" => ingest::run(ctx),
            s if IMAGE_STAGES.contains(&s) && !ctx.has_images() => Ok(skipped_image_stage()),
            "features" => frontend::features(ctx),
            "pairs" => frontend::pairs(ctx),
            "matches" => frontend::matches(ctx),
            "tracks" => frontend::tracks(ctx),
            "dg" => dg::run(ctx),
            "iso" => iso::run(ctx),
            "report" => report::run(ctx),
            _ => unreachable!("stage list"),
        }
        .with_context(|| format!("stage `{stage}` failed"))?;
        let seconds = t0.elapsed().as_secs_f64();
        let mut report = out.report;
        if let serde_json::Value::Object(m) = &mut report {
            m.insert("stage".into(), stage.into());
            m.insert("wall_seconds".into(), seconds.into());
            m.insert("skipped".into(), out.skipped.into());
        }
        let mut artifacts = out.artifacts;
        ctx.ws.write_json_artifact(stage, "report.json", &report, true, &mut artifacts)?;
        ctx.ws.finish_stage(stage, d, artifacts, out.skipped)?;
        runs.push(StageRun {
            stage: stage.into(),
            action: if out.skipped { "skipped".into() } else { "ran".into() },
            seconds,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(runs)
}

/// The image front-end stages without frames have nothing to do.
fn skipped_image_stage() -> StageOutput {
    StageOutput {
        artifacts: BTreeMap::new(),
        report: serde_json::json!({ "note": "no [input] images: stage skipped; the adjustment uses the given observations" }),
        skipped: true,
    }
}

/// isopipe writes only below `WORKSPACE/<stage>/`. Refuse to run when an input (after
/// resolving symlinks and `..`) lies there, so a run can never overwrite its own inputs.
fn guard_inputs(ctx: &Ctx) -> Result<()> {
    let c = &ctx.cfg.config;
    let ws = ctx.ws.root.canonicalize().unwrap_or_else(|_| ctx.ws.root.clone());
    let stage_dirs: Vec<std::path::PathBuf> = STAGES.iter().map(|s| ws.join(s)).collect();
    let mut inputs: Vec<std::path::PathBuf> = Vec::new();
    if c.input.pos != ingest::POS_FROM_EXIF {
        inputs.push(ctx.cfg.resolve(&c.input.pos));
    }
    inputs.extend(c.input.control.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.observations.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.images.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.push(ctx.cfg.path.clone());
    for p in inputs {
        let Ok(real) = p.canonicalize() else { continue };
        if real == ws || stage_dirs.iter().any(|d| real.starts_with(d)) || ws.starts_with(&real) && real.is_file() {
            bail!(
                "input {} resolves to {}, inside the workspace folders isopipe writes ({}): move the input or choose another [input] workspace",
                p.display(),
                real.display(),
                ws.display()
            );
        }
    }
    Ok(())
}

/// Per-stage state for `isopipe status`.
pub fn status(ctx: &Ctx) -> Result<Vec<(String, StageState)>> {
    let deps = ctx.dependencies()?;
    Ok(STAGES.iter().map(|s| (s.to_string(), ctx.ws.state(s, &deps[s]))).collect())
}
