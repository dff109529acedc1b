//! The `isopipe` command line. Exit codes: 0 ok, 1 comparison out of tolerance, 2 error.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use isopipe::config::Config;
use isopipe::simulate::{simulate, BlockSpec};
use isopipe::stages::{self, report, Ctx, Selection};
use isopipe::workspace::{StageId, StageState, Workspace};

#[derive(Parser)]
#[command(
    name = "isopipe",
    version,
    about = "Integrated Sensor Orientation and direct georeferencing for aerial frame-camera blocks with GNSS/INS"
)]
struct Cli {
    /// No progress bars or warnings on stderr.
    #[arg(long, short, global = true)]
    quiet: bool,
    /// Also write plain, timestamped progress and warning lines to this file (appended).
    #[arg(long, global = true, value_name = "FILE")]
    log: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the stale stages of the pipeline (all by default) and print the DG vs ISO comparison.
    Run {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        /// Run only this stage (its upstream stages must be fresh).
        #[arg(long, value_name = "STAGE", value_enum)]
        only: Option<StageId>,
        /// Start at this stage.
        #[arg(long, value_name = "STAGE", value_enum)]
        from: Option<StageId>,
        /// Stop after this stage.
        #[arg(long, value_name = "STAGE", value_enum)]
        until: Option<StageId>,
        /// Run the selected stages even when fresh.
        #[arg(long)]
        force: bool,
        /// Workspace folder (overrides `[input] workspace`; relative to the current folder).
        #[arg(long)]
        workspace: Option<PathBuf>,
    },
    /// Write a pipeline.toml inferred from every frame's metadata (POS from EXIF/XMP, the block
    /// camera, terrain height, σ, nominal mounting) and say what was found, guessed and must be
    /// checked.
    Init {
        /// Folder of the frames.
        #[arg(long)]
        images: PathBuf,
        /// The configuration file to write.
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        /// Overwrite an existing configuration file.
        #[arg(long)]
        force: bool,
    },
    /// Say per stage whether it is fresh, stale (and why) or missing.
    Status {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        /// Workspace folder (overrides `[input] workspace`).
        #[arg(long)]
        workspace: Option<PathBuf>,
    },
    /// Compare two runs (workspace folders or report.json files); exit 1 when they differ
    /// beyond tolerance.
    Compare {
        a: PathBuf,
        b: PathBuf,
        /// Tolerance on lengths: lever arm, check-point RMSE (m).
        #[arg(long, default_value_t = 0.001)]
        tolerance: f64,
        /// Tolerance on boresight angles (arcsec).
        #[arg(long, default_value_t = 1.0)]
        tolerance_arcsec: f64,
    },
    /// Write the oriented block of an ISO run for other software: OPK text (Pix4D, Metashape),
    /// OpenSfM reconstruction.json or Metashape XML cameras (README, Exchange formats).
    Export {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        #[arg(long, value_enum)]
        format: isopipe::io::export::ExportFormat,
        /// The ISO run whose result is written.
        #[arg(long, value_enum, default_value = "method1")]
        run: ExportRun,
        /// The file to write.
        #[arg(long)]
        out: PathBuf,
        /// Workspace folder (overrides `[input] workspace`).
        #[arg(long)]
        workspace: Option<PathBuf>,
    },
    /// Measure the control and check points on a local page (127.0.0.1, a random token in the
    /// URL): chips around each point's DG prediction, a proposed centre, every confirmed click
    /// written to the observation CSV at once (README, Measuring control points).
    Measure {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        /// The observation CSV to write (and continue from); default measured_observations.csv
        /// next to the configuration.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Port on 127.0.0.1 (0: any free one).
        #[arg(long, default_value_t = 8765)]
        port: u16,
        /// Print the page's URL (with its token) as the first line of stdout.
        #[arg(long)]
        print_url: bool,
    },
    /// Sharded stages (features, matches): plan N shards, run them (in this process, as local
    /// processes, a Slurm array job or a Kubernetes Indexed Job), merge them into the stage
    /// exactly as a run in one process writes it (README, Scale: sharded stages).
    Shard {
        #[command(subcommand)]
        action: ShardCommand,
    },
    /// Simulate a block with ground truth: CSVs, a ready-to-run pipeline.toml and truth.json.
    Simulate {
        /// A built-in block: habib2010, habib2010_one_direction, small, scale1000, scale5000, scale10000,
        /// rendered_small.
        #[arg(long, conflicts_with = "block")]
        preset: Option<String>,
        /// A block definition TOML (the format of `--print-block`).
        #[arg(long)]
        block: Option<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        seed: Option<u64>,
        /// Predict σ of mounting parameters and IOP, their correlations and the check-point
        /// accuracy from the noise-free block, and flag what the flight cannot determine.
        #[arg(long)]
        plan: bool,
        /// Print the block definition TOML (of the preset) and exit.
        #[arg(long)]
        print_block: bool,
        /// Render the frames into OUT/frames (ray-cast terrain, textured, with signalised
        /// targets on control and check points); pipeline.toml then reads the frames and only
        /// the control/check point measurements (control_observations.csv).
        #[arg(long)]
        render: bool,
        /// Camera resolution divisor K for --render: frames of width/K × height/K pixels.
        #[arg(long, default_value_t = 1, requires = "render")]
        scale: u32,
        /// Frame format for --render: jpeg, png or tiff.
        #[arg(long, default_value = "jpeg", requires = "render")]
        format: String,
        /// JPEG quality for --render (1–100).
        #[arg(long, default_value_t = 92, requires = "render")]
        jpeg_quality: u8,
        /// Sub-pixel rays per pixel along each axis for --render.
        #[arg(long, default_value_t = 3, requires = "render")]
        supersampling: u32,
        /// A photo to mirror over the ground as texture for --render (default: procedural).
        #[arg(long, requires = "render", conflicts_with = "ground")]
        texture: Option<PathBuf>,
        /// Procedural ground for --render: procedural, crops (crop rows and orchards),
        /// nir (low-contrast near-infrared fields) or water_sand (a shore).
        #[arg(long, requires = "render", default_value = "procedural")]
        ground: String,
        /// Illumination change between frames for --render, 0–1 (gain, gradient, cloud shadows).
        #[arg(long, requires = "render", default_value_t = 0.0)]
        illumination: f64,
        /// Write the truth poses into the frames' metadata in a drone dialect: dji, sensefly,
        /// camera (Pix4D) or exif-gps (JPEG only); `isopipe init --images OUT/frames` reads
        /// them back.
        #[arg(long, requires = "render", value_name = "DIALECT")]
        metadata: Option<String>,
        /// With --metadata sensefly or dji: the camera is turned by DEG about its optical axis
        /// in a mount fixed to the airframe (the airframe attitude written differs by it).
        #[arg(long, requires = "metadata", value_name = "DEG", default_value_t = 0.0, allow_hyphen_values = true)]
        mount_turn: f64,
    },
}

#[derive(Subcommand)]
enum ShardCommand {
    /// Split a stage into N deterministic shards (WORKSPACE/shards/STAGE/plan.json); its
    /// upstream stages must be fresh.
    Plan {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        #[arg(long, value_enum)]
        stage: StageId,
        #[arg(long)]
        shards: usize,
        /// Workspace folder (overrides `[input] workspace`).
        #[arg(long)]
        workspace: Option<PathBuf>,
    },
    /// Run shard --index in this process (a done shard is left as it is), or without --index
    /// every shard of the plan through --executor.
    Run {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        #[arg(long, value_enum)]
        stage: StageId,
        /// The shard to run here (0 to N-1).
        #[arg(long, conflicts_with_all = ["executor", "jobs", "wait"])]
        index: Option<usize>,
        /// Where the shards run: local processes, a Slurm array job (submitted with sbatch),
        /// or a Kubernetes Indexed Job manifest (written, not applied).
        #[arg(long, value_enum, default_value = "local")]
        executor: isopipe::shard::executor::Executor,
        /// At most this many shards at once (local default: the number of cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// CPUs (worker threads) per shard.
        #[arg(long)]
        cpus_per_shard: Option<usize>,
        /// Slurm: wait until the array job ends and check every shard is done.
        #[arg(long)]
        wait: bool,
        /// Slurm with --wait: give up after this many seconds.
        #[arg(long, requires = "wait")]
        timeout: Option<u64>,
        /// Slurm: one more `#SBATCH` option (repeatable), e.g. --sbatch-arg=--partition=short.
        #[arg(long, allow_hyphen_values = true)]
        sbatch_arg: Vec<String>,
        /// Kubernetes: the container image with isopipe on its PATH.
        #[arg(long, default_value = concat!("isopipe:", env!("CARGO_PKG_VERSION")))]
        image: String,
        /// Kubernetes: the PersistentVolumeClaim holding the project folder.
        #[arg(long, default_value = "isopipe-data")]
        claim: String,
        /// Workspace folder (overrides `[input] workspace`).
        #[arg(long)]
        workspace: Option<PathBuf>,
    },
    /// Check every shard is done under the current plan and write the stage's artifacts and
    /// manifest as a run in one process does.
    Merge {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        #[arg(long, value_enum)]
        stage: StageId,
        /// Workspace folder (overrides `[input] workspace`).
        #[arg(long)]
        workspace: Option<PathBuf>,
    },
    /// Say per shard of the plan whether it is done, missing or stale.
    Status {
        #[arg(short, long, default_value = "pipeline.toml")]
        config: PathBuf,
        #[arg(long, value_enum)]
        stage: StageId,
        /// Workspace folder (overrides `[input] workspace`).
        #[arg(long)]
        workspace: Option<PathBuf>,
    },
}

/// The ISO runs `isopipe export --run` takes (their workspace folders `iso/<name>/`).
#[derive(Clone, Copy, clap::ValueEnum)]
#[value(rename_all = "snake_case")]
enum ExportRun {
    Method1,
    Method2,
    TwoStep,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Rust ignores SIGPIPE, so printing into a closed pipe (`isopipe simulate … | head -1`)
    // panicked; with the default action the process ends quietly, as other Unix tools do. Not
    // for the measurement server, whose peers may close their connections at any time.
    #[cfg(unix)]
    if !matches!(cli.command, Command::Measure { .. }) {
        // SAFETY: before any thread is started; it only resets a signal disposition.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    match dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(2)
        }
    }
}

fn dispatch(cli: Cli) -> Result<ExitCode> {
    if let Some(p) = &cli.log {
        isopipe::progress::init_log(p).with_context(|| format!("opening the log file {}", p.display()))?;
    }
    match cli.command {
        Command::Run { config, only, from, until, force, workspace } => {
            let cfg = load(&config, workspace)?;
            let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet: cli.quiet };
            let runs = stages::run(&ctx, &Selection { only, from, until, force })?;
            for r in &runs {
                println!("{:8} {:8} {:7.2} s", r.stage, r.action, r.seconds);
            }
            let md = ctx.ws.report_dir().join("report.md");
            if runs.iter().any(|r| r.stage == "report") && md.exists() {
                println!();
                print!("{}", std::fs::read_to_string(&md)?);
                println!("\nReport: {}", md.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Init { images, config, force } => {
            let out = isopipe::init::init(&isopipe::init::InitOptions { images, config, force })?;
            print!("{}", out.summary);
            Ok(ExitCode::SUCCESS)
        }
        Command::Status { config, workspace } => {
            let cfg = load(&config, workspace)?;
            let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet: cli.quiet };
            let states = stages::status(&ctx)?;
            for (stage, state) in &states {
                let stage = stage.name();
                match state {
                    StageState::Fresh => println!("{stage:8} fresh"),
                    StageState::Missing => println!("{stage:8} missing"),
                    StageState::Stale(why) => println!("{stage:8} stale: {}", why.join("; ")),
                    StageState::Waiting(why) => println!("{stage:8} waiting: {}", why.join("; ")),
                }
            }
            // What `run` would cost now.
            let cost = stages::rerun_cost(&ctx, &states);
            if cost.stages.is_empty() {
                println!("\nrun: nothing to redo");
            } else {
                let names: Vec<&str> = cost.stages.iter().map(|s| s.name()).collect();
                let took = cost
                    .last_seconds
                    .map_or("not all of them ran before".to_string(), |s| format!("last time they took {s:.1} s"));
                let frames = if cost.frames > 0 {
                    format!(", the image stages over {} frames", cost.frames)
                } else {
                    String::new()
                };
                println!("\nrun: redoes {} stage(s) ({}){frames}; {took}", names.len(), names.join(", "));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Shard { action } => shard(action, cli.quiet),
        Command::Measure { config, out, port, print_url } => measure(&config, out, port, print_url, cli.quiet),
        Command::Compare { a, b, tolerance, tolerance_arcsec } => compare(&a, &b, tolerance, tolerance_arcsec),
        Command::Export { config, format, run, out, workspace } => {
            let cfg = load(&config, workspace)?;
            let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet: cli.quiet };
            export(&ctx, format, run, &out)
        }
        Command::Simulate {
            preset,
            block,
            out,
            seed,
            plan,
            print_block,
            render,
            scale,
            format,
            jpeg_quality,
            supersampling,
            texture,
            ground,
            illumination,
            metadata,
            mount_turn,
        } => {
            let mut spec = match (&preset, &block) {
                (Some(p), _) => BlockSpec::preset(p).with_context(|| {
                    format!("unknown preset `{p}`: expected one of {}", isopipe::simulate::spec::PRESETS.join(", "))
                })?,
                (None, Some(f)) => {
                    let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
                    let mut spec: BlockSpec =
                        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?;
                    spec.resolve(f.parent().unwrap_or(Path::new(".")))?;
                    spec
                }
                (None, None) => bail!("give --preset NAME or --block FILE"),
            };
            if let Some(s) = seed {
                spec.seed = s;
            }
            if print_block {
                print!("{}", toml::to_string(&spec)?);
                return Ok(ExitCode::SUCCESS);
            }
            if plan {
                let p = isopipe::simulate::plan::plan(&spec)?;
                print!("{}", p.text());
                if let Some(out) = &out {
                    std::fs::create_dir_all(out)?;
                    isopipe::io::write_atomic(&out.join("plan.json"), &serde_json::to_vec_pretty(&p)?)?;
                }
                return Ok(ExitCode::SUCCESS);
            }
            let out = out.context("give --out DIR")?;
            guard_output(&out)?;
            if render {
                use isopipe::simulate::render::{self, FrameFormat, RenderOptions, TextureSource};
                let opts = RenderOptions {
                    scale,
                    format: FrameFormat::parse(&format)
                        .with_context(|| format!("unknown --format `{format}`: expected jpeg, png or tiff"))?,
                    jpeg_quality,
                    supersampling,
                    texture: match texture {
                        Some(path) => TextureSource::Image { path, metres_per_px: None },
                        None => match ground.as_str() {
                            "procedural" => TextureSource::Procedural,
                            "crops" => TextureSource::CropFields,
                            "nir" => TextureSource::LowContrast,
                            "water_sand" => TextureSource::WaterSand,
                            g => bail!("unknown --ground `{g}`: expected procedural, crops, nir or water_sand"),
                        },
                    },
                    illumination_change: illumination,
                    metadata: metadata
                        .map(|m| {
                            isopipe::simulate::metadata::MetadataDialect::parse(&m).with_context(|| {
                                format!(
                                    "unknown --metadata `{m}`: expected one of {}",
                                    isopipe::simulate::metadata::MetadataDialect::NAMES.join(", ")
                                )
                            })
                        })
                        .transpose()?,
                    mount_turn_deg: mount_turn,
                    ..RenderOptions::default()
                };
                let spec = render::rendered_spec(&spec, &opts)?;
                let sim = simulate(&spec);
                let n = sim.truth.images.len();
                let quiet = cli.quiet;
                let summary = render::write_rendered_block(&sim, &opts, &out, |i, p| {
                    if !quiet {
                        eprintln!("rendered {}/{n}: {}", i + 1, p.display());
                    }
                })
                .with_context(|| format!("rendering into {}", out.display()))?;
                println!(
                    "simulated `{}`: {} frames of {}×{} px ({:.1} MB, {:.1} s), {} control/check points → {}",
                    spec.name,
                    summary.frames,
                    summary.width_px,
                    summary.height_px,
                    summary.bytes as f64 / 1e6,
                    summary.seconds,
                    sim.control_rows.len(),
                    out.display()
                );
                println!("run it: isopipe run -c {}", out.join("pipeline.toml").display());
                if opts.metadata.is_some() {
                    println!(
                        "or from the frames' metadata alone: isopipe init --images {} --config {}",
                        out.join(render::FRAMES_DIR).display(),
                        out.join("from_metadata.toml").display()
                    );
                }
                return Ok(ExitCode::SUCCESS);
            }
            let sim = simulate(&spec);
            sim.write(&out).with_context(|| format!("writing {}", out.display()))?;
            println!(
                "simulated `{}`: {} images, {} points, {} observations → {}",
                spec.name,
                sim.truth.images.len(),
                sim.truth.points.len(),
                sim.obs_rows.len(),
                out.display()
            );
            println!("run it: isopipe run -c {}", out.join("pipeline.toml").display());
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn load(config: &Path, workspace: Option<PathBuf>) -> Result<isopipe::config::LoadedConfig> {
    let mut cfg = Config::load(config)?;
    if let Some(w) = workspace {
        let w = if w.is_absolute() { w } else { std::env::current_dir()?.join(w) };
        cfg.config.input.workspace = w.display().to_string();
    }
    Ok(cfg)
}

/// `isopipe export`: the block and the chosen ISO result from the workspace, written in
/// `format` (the OPK text in `[crs] output` when that is a projected CRS).
fn export(ctx: &Ctx, format: isopipe::io::export::ExportFormat, run: ExportRun, out: &Path) -> Result<ExitCode> {
    let key = match run {
        ExportRun::Method1 => "method1",
        ExportRun::Method2 => "method2",
        ExportRun::TwoStep => "two_step",
    };
    if let Some((_, state)) = stages::status(ctx)?.into_iter().find(|(s, _)| *s == StageId::Iso) {
        if !matches!(state, StageState::Fresh) {
            isopipe::progress::warn(ctx.quiet, "the iso stage is not fresh: the export is of its last run");
        }
    }
    let (block, _) = ctx.load_block()?;
    let result = ctx.ws.load_iso_result(key).with_context(|| {
        format!("no ISO result `{key}` in the workspace: run `isopipe run` with \"{key}\" in [iso] methods")
    })?;
    let crs = ctx.output_crs(&block)?;
    let oriented = isopipe::io::export::OrientedBlock::from_block_and_iso(&block, &result).with_markers_of(&block);
    println!("{}", isopipe::io::export::write_export(format, &oriented, crs.as_ref(), out)?);
    Ok(ExitCode::SUCCESS)
}

/// `isopipe shard …`.
fn shard(action: ShardCommand, quiet: bool) -> Result<ExitCode> {
    use isopipe::shard::{self, executor};
    match action {
        ShardCommand::Plan { config, stage, shards, workspace } => {
            let cfg = load(&config, workspace)?;
            let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet };
            let p = shard::plan(&ctx, stage, shards)?;
            let what = if p.kept { "kept (identical plan; done shards stay done)" } else { "written" };
            println!(
                "{stage}: {} shards planned, fingerprint {}: {} {what}",
                p.shards,
                &p.fingerprint[..12],
                p.path.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        ShardCommand::Run {
            config,
            stage,
            index,
            executor: exec,
            jobs,
            cpus_per_shard,
            wait,
            timeout,
            sbatch_arg,
            image,
            claim,
            workspace,
        } => {
            let workspace = workspace.map(|w| std::path::absolute(&w)).transpose()?;
            let cfg = load(&config, workspace.clone())?;
            let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet };
            if let Some(i) = index {
                match shard::run_one(&ctx, stage, i)? {
                    shard::RunOutcome::Ran { seconds, peak_rss_mib } => {
                        let peak =
                            peak_rss_mib.map(|p| format!(", peak resident memory {p:.0} MiB")).unwrap_or_default();
                        println!("{stage}: shard {i} ran in {seconds:.2} s{peak}")
                    }
                    shard::RunOutcome::AlreadyDone => println!("{stage}: shard {i} was done already: nothing to do"),
                }
                return Ok(ExitCode::SUCCESS);
            }
            let (n, digest) = shard::current_plan_info(&ctx, stage)?;
            let inv = executor::Invocation {
                exe: std::env::current_exe().context("locating the isopipe binary")?,
                config: config.clone(),
                workspace,
                cwd: std::env::current_dir()?,
            };
            let opts = executor::ClusterOptions { jobs, cpus_per_shard, sbatch_args: sbatch_arg, image, claim };
            match exec {
                executor::Executor::Local => {
                    let s = executor::run_local(&ctx, stage, &inv, jobs, cpus_per_shard)?;
                    println!(
                        "{stage}: {} shard(s) ran in {:.2} s, {} done already; merge: isopipe shard merge -c {} --stage {stage}",
                        s.ran,
                        s.seconds,
                        s.already_done,
                        config.display()
                    );
                }
                executor::Executor::Slurm => {
                    let script = executor::write_slurm_script(&ctx, stage, &inv, n, &opts)?;
                    let id = executor::submit_slurm(&script, &inv.cwd)?;
                    println!("{id}");
                    if !quiet {
                        eprintln!("{stage}: Slurm array job {id} of {n} tasks submitted ({})", script.display());
                    }
                    if wait {
                        executor::wait_slurm(&ctx, stage, &id, timeout.map(std::time::Duration::from_secs))?;
                        if !quiet {
                            eprintln!("{stage}: Slurm job {id} done, every shard complete");
                        }
                    }
                }
                executor::Executor::K8s => {
                    let path = std::path::absolute(executor::write_k8s_job(&ctx, stage, &inv, n, &digest, &opts)?)?;
                    println!("{}", path.display());
                    if !quiet {
                        eprintln!(
                            "{stage}: Indexed Job of {n} completions written; apply it with `kubectl apply -f {}`",
                            path.display()
                        );
                    }
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        ShardCommand::Merge { config, stage, workspace } => {
            let cfg = load(&config, workspace)?;
            let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet };
            let m = shard::merge(&ctx, stage)?;
            let peak = m
                .max_shard_peak_rss_mib
                .map(|p| format!("; largest shard peak resident memory {p:.0} MiB"))
                .unwrap_or_default();
            println!("{stage}: {} shards merged in {:.2} s{peak}", m.shards, m.seconds);
            Ok(ExitCode::SUCCESS)
        }
        ShardCommand::Status { config, stage, workspace } => {
            let cfg = load(&config, workspace)?;
            let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet };
            let states = shard::shard_states(&ctx, stage)?;
            for (i, s) in states.iter().enumerate() {
                match s {
                    shard::ShardState::Done => println!("{i:4} done"),
                    shard::ShardState::Missing => println!("{i:4} missing"),
                    shard::ShardState::Damaged(why) => println!("{i:4} damaged: {why}"),
                    shard::ShardState::Stale { fingerprint } => {
                        println!(
                            "{i:4} stale: produced under fingerprint {} or another plan",
                            &fingerprint[..fingerprint.len().min(12)]
                        )
                    }
                }
            }
            let done = states.iter().filter(|s| **s == shard::ShardState::Done).count();
            println!("{done} of {} shards done", states.len());
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// `isopipe measure`: the ingested inputs, the session of the output CSV, the local server.
fn measure(config: &Path, out: Option<PathBuf>, port: u16, print_url: bool, quiet: bool) -> Result<ExitCode> {
    let cfg = load(config, None)?;
    let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet };
    let out = out.unwrap_or_else(|| isopipe::measure::default_out(&ctx));
    isopipe::measure::guard_out(&ctx, &out)?;
    let project = isopipe::measure::prepare(&ctx, &out)?;
    isopipe::measure::server::serve(project, port, print_url)?;
    Ok(ExitCode::SUCCESS)
}

/// The simulator writes only into an empty folder or one it wrote before.
fn guard_output(out: &Path) -> Result<()> {
    if out.is_dir() && std::fs::read_dir(out)?.next().is_some() && !out.join("truth.json").exists() {
        bail!("{}: folder exists and does not hold a simulated block; choose an empty or new folder", out.display());
    }
    Ok(())
}

fn compare(a: &Path, b: &Path, tol_m: f64, tol_arcsec: f64) -> Result<ExitCode> {
    let ra = report::load_report(a)?;
    let rb = report::load_report(b)?;
    let mut worst_out = false;
    println!("{:16} {:28} {:>12} {:>12} {:>10}", "run", "quantity", "A", "B", "diff");
    for (name, x) in &ra.runs {
        let Some(y) = rb.runs.get(name) else {
            println!("{name:16} only in A");
            continue;
        };
        let mut row = |q: String, va: f64, vb: f64, tol: f64, scale: f64| {
            let d = (va - vb) * scale;
            let out = d.abs() > tol;
            worst_out |= out;
            println!("{name:16} {q:28} {va:12.5} {vb:12.5} {d:10.5}{}", if out { "  OUT" } else { "" });
        };
        for i in 0..3 {
            row(format!("lever_arm_m[{i}]"), x.lever_arm_m[i], y.lever_arm_m[i], tol_m, 1.0);
        }
        for i in 0..3 {
            row(format!("boresight_deg[{i}] (diff ″)"), x.boresight_deg[i], y.boresight_deg[i], tol_arcsec, 3600.0);
        }
        for i in 0..3 {
            row(format!("check_rmse_m[{i}]"), x.check_rmse_m[i], y.check_rmse_m[i], tol_m, 1.0);
        }
    }
    for name in rb.runs.keys() {
        if !ra.runs.contains_key(name) {
            println!("{name:16} only in B");
        }
    }
    Ok(if worst_out { ExitCode::from(1) } else { ExitCode::SUCCESS })
}
