//! `tpg-sim`: the simulated hardware and the offline lab.
//!
//! * `tpg-sim experiment --preset NAME --out DIR`: the paper's experiments (docs/lab.md);
//! * `tpg-sim tune --preset NAME --controller KIND`: tune one controller kind on the simulator
//!   (on the preset's plant ensemble, `[tune.ensemble]`);
//! * `tpg-sim tune --plant plant.toml [--finger N] --out fragment.toml`: tune one finger of the
//!   daemon on an ensemble around a fitted plant and write the config fragment;
//! * `tpg-sim robustness --preset NAME --plants N [--seed S]`: every controller on N plants drawn
//!   with a seed the tuner did not use;
//! * `tpg-sim fit --record FILE --out plant.toml [--finger N]`: fit the simulator's plant to an
//!   identification record (docs/lab.md, "Fitting");
//! * `tpg-sim serve --serial-pty PATH | --can IFACE`: the MCU emulator (docs/protocol.md).

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Parser, Subcommand, ValueEnum};
use tpgd::control::ControllerKind;
use tpgd::sim::fit::{self, FitOptions};
use tpgd::sim::lab::robustness::{self, RobustnessOptions};
use tpgd::sim::lab::tune;
use tpgd::sim::lab::{self, ExperimentOptions, Preset};
use tpgd::sim::mcu::serve::{self, ServeArgs};

#[derive(Parser)]
#[command(
    name = "tpg-sim",
    version,
    about = "Simulated tri-finger gripper: MCU emulator, offline lab and tuner"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Kind {
    Fopid,
    Cppc,
    Acrppc,
}

impl From<Kind> for ControllerKind {
    fn from(k: Kind) -> Self {
        match k {
            Kind::Fopid => ControllerKind::Fopid,
            Kind::Cppc => ControllerKind::Cppc,
            Kind::Acrppc => ControllerKind::Acrppc,
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Emulate the gripper's MCU on a pty or a CAN interface.
    Serve(ServeArgs),
    /// Run a preset's scenarios with each of its controllers; write metrics, samples and plots.
    Experiment {
        /// Preset name (a file in --presets-dir) or path to a .toml file.
        #[arg(long, default_value = "paper")]
        preset: String,
        /// Output directory.
        #[arg(long, default_value = "lab-out")]
        out: PathBuf,
        /// Directory of the named presets.
        #[arg(long, default_value = lab::DEFAULT_PRESET_DIR)]
        presets_dir: PathBuf,
        /// Only this scenario (repeatable).
        #[arg(long = "scenario")]
        scenarios: Vec<String>,
        /// Only this controller entry (repeatable).
        #[arg(long = "controller")]
        controllers: Vec<String>,
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
        /// Multiply Kp, Ki and Kd of every controller by this (the paper's output unit, in V per
        /// paper unit).
        #[arg(long)]
        gain_scale: Option<f64>,
    },
    /// Run every controller of a preset on N plants of its ensemble ([tune.ensemble]) drawn with
    /// a seed the tuner did not use; write pass rates, IAE/ITAE percentiles and a plot.
    Robustness {
        /// Preset name (a file in --presets-dir) or path to a .toml file.
        #[arg(long, default_value = "paper")]
        preset: String,
        /// How many plants to draw.
        #[arg(long, default_value_t = 100)]
        plants: usize,
        /// Seed of the draws (default: the tuning seed + 1000; the tuning seed is refused).
        #[arg(long)]
        seed: Option<u64>,
        /// Output directory.
        #[arg(long, default_value = "robustness-out")]
        out: PathBuf,
        /// Directory of the named presets.
        #[arg(long, default_value = lab::DEFAULT_PRESET_DIR)]
        presets_dir: PathBuf,
        /// Only this scenario (repeatable).
        #[arg(long = "scenario")]
        scenarios: Vec<String>,
        /// Only this controller entry (repeatable).
        #[arg(long = "controller")]
        controllers: Vec<String>,
        /// Skip the PNG plot.
        #[arg(long)]
        no_plots: bool,
    },
    /// Fit the simulator's plant parameters for one finger to a recording (an identification
    /// record, `tpgctl identify`): write plant.toml and a plot of recorded vs replayed.
    Fit {
        /// The recording (CSV in the sample schema, docs/recording.md).
        #[arg(long)]
        record: PathBuf,
        /// The fitted plant (plant.toml).
        #[arg(long, default_value = "plant.toml")]
        out: PathBuf,
        /// The finger to fit (default: the record's only finger).
        #[arg(long)]
        finger: Option<usize>,
        /// The plot (default: --out with .png).
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Nelder–Mead starts, run in parallel.
        #[arg(long, default_value_t = FitOptions::default().starts)]
        starts: usize,
        /// Nelder–Mead iterations per start.
        #[arg(long, default_value_t = FitOptions::default().iterations)]
        iterations: u64,
        /// Levenberg–Marquardt iterations of the polish.
        #[arg(long, default_value_t = FitOptions::default().polish_iterations)]
        polish_iterations: usize,
        /// Replay windows used in the search (evenly spread; all are replayed for the report).
        #[arg(long, default_value_t = FitOptions::default().search_windows)]
        search_windows: usize,
        /// Replay window length, s.
        #[arg(long, default_value_t = FitOptions::default().window_s)]
        window_s: f64,
        /// Seed of the perturbed starts.
        #[arg(long, default_value_t = FitOptions::default().seed)]
        seed: u64,
    },
    /// Tune every entry of one controller kind in a preset and print (and write) the TOML
    /// snippet; or, with --plant, tune one finger of the daemon on a fitted plant (`tpg-sim fit`)
    /// and write a config fragment for it (docs/lab.md "Tuning on a fitted plant").
    Tune {
        /// Preset name or path (default "paper"; with --plant "tpgd-default", whose scenarios
        /// and tuner settings are used).
        #[arg(long)]
        preset: Option<String>,
        /// Which kind to tune (without --plant; with it, the finger's configured kind).
        #[arg(
            long,
            value_enum,
            required_unless_present = "plant",
            conflicts_with = "plant"
        )]
        controller: Option<Kind>,
        /// Directory of the named presets.
        #[arg(long, default_value = lab::DEFAULT_PRESET_DIR)]
        presets_dir: PathBuf,
        /// Override the swarm size.
        #[arg(long, requires = "iterations")]
        particles: Option<usize>,
        /// Override the swarm iterations.
        #[arg(long, requires = "particles")]
        iterations: Option<u64>,
        /// Also write the snippet to this file; with --plant, the config fragment (required).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override the ensemble's plant count ([tune.ensemble] count; 0: the nominal plant).
        /// With --plant: the tuning plants drawn around the fitted plant.
        #[arg(long)]
        plants: Option<usize>,
        #[command(flatten)]
        fitted: PlantArgs,
    },
}

/// `tpg-sim tune --plant`'s own options.
#[derive(clap::Args)]
struct PlantArgs {
    /// A fitted plant (plant.toml of `tpg-sim fit`): tune one finger on an ensemble centred on it.
    #[arg(long)]
    plant: Option<PathBuf>,
    /// The finger to tune, 0-2 (default: the finger the plant was fitted on, [fit] finger).
    #[arg(long, requires = "plant")]
    finger: Option<usize>,
    /// The daemon's configuration: the finger's controller (kind and starting gains), limits and
    /// calibration, and the file the fragment must merge into (default: the embedded
    /// config/tpgd.toml).
    #[arg(long, requires = "plant")]
    config: Option<PathBuf>,
    /// Search and validation size: "small" (CI: 8 particles x 5 rounds on 6 plants, validated on
    /// 16) or "rig" (24 x 31 on 16, validated on 100).
    #[arg(long, value_enum, default_value = "small", requires = "plant")]
    budget: BudgetArg,
    /// Validation plants (default: the budget's).
    #[arg(long, requires = "plant")]
    validation_plants: Option<usize>,
    /// Seed of the tuning plants.
    #[arg(long, default_value_t = 1, requires = "plant")]
    seed: u64,
    /// Seed of the validation plants (default: --seed + 1000; --seed itself is refused).
    #[arg(long, requires = "plant")]
    validation_seed: Option<u64>,
    /// Share of validation plants that must pass, else no fragment is written.
    #[arg(long, default_value_t = 0.9, requires = "plant")]
    min_pass: f64,
    /// Factor on the fit's sigmas for the ensemble (a fit's sigma ignores model error).
    #[arg(long, default_value_t = 2.0, requires = "plant")]
    sigma_scale: f64,
    /// Score these scenarios of the preset (repeatable; default step-0s and sine-0s).
    #[arg(long = "scenario", requires = "plant")]
    scenarios: Vec<String>,
    /// Write the predicted responses (current and proposed gains on the fitted plant) as PNGs
    /// into this directory.
    #[arg(long, requires = "plant")]
    plots: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum BudgetArg {
    Small,
    Rig,
}

/// `tpg-sim tune --plant`: tune, validate, predict, write the fragment.
fn tune_plant(
    plant_path: &std::path::Path,
    a: &PlantArgs,
    preset_path: &std::path::Path,
    out: &std::path::Path,
    particles: Option<(usize, u64)>,
    plants: Option<usize>,
) -> anyhow::Result<()> {
    use tpgd::sim::fitted::FittedPlant;
    use tpgd::sim::lab::plant_tune::{self, Budget, FittedEnsemble, PlantTuneOptions};
    let fitted = FittedPlant::load(plant_path).map_err(|e| anyhow::anyhow!("--plant: {e}"))?;
    let finger = a.finger.unwrap_or(fitted.fit.finger);
    if finger >= tpgd::protocol::FINGERS {
        anyhow::bail!(
            "--finger {finger}: expected 0..={} (the gripper has {} fingers)",
            tpgd::protocol::FINGERS - 1,
            tpgd::protocol::FINGERS
        );
    }
    if finger != fitted.fit.finger {
        eprintln!(
            "note: {} was fitted on finger {} ([fit] finger); tuning finger {finger} on it",
            plant_path.display(),
            fitted.fit.finger
        );
    }
    let (base_text, base_origin) = match &a.config {
        Some(path) => (
            tpgd::config::read_text(path).map_err(|e| anyhow::anyhow!("--config: {e}"))?,
            path.display().to_string(),
        ),
        None => (
            tpgd::config::DEFAULT_CONFIG_TOML.to_string(),
            tpgd::config::EMBEDDED_ORIGIN.to_string(),
        ),
    };
    let config = tpgd::config::Config::load_str(&base_text, &base_origin)
        .map_err(|e| anyhow::anyhow!("--config: {e}"))?;
    let finger_config = config.finger[finger].clone();
    let base = Preset::load(preset_path).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
    let mut budget = match a.budget {
        BudgetArg::Small => Budget::SMALL,
        BudgetArg::Rig => Budget::RIG,
    };
    if let Some((p, i)) = particles {
        budget.particles = p;
        budget.iterations = i;
    }
    if let Some(n) = plants {
        budget.plants = n;
    }
    if let Some(n) = a.validation_plants {
        budget.validation_plants = n;
    }
    let options = PlantTuneOptions {
        finger,
        budget,
        seed: a.seed,
        validation_seed: a.validation_seed.unwrap_or(a.seed.wrapping_add(1000)),
        min_pass: a.min_pass,
        scenarios: a.scenarios.clone(),
    };
    let ensemble = FittedEnsemble::new(&fitted, a.sigma_scale)?;
    eprintln!(
        "tuning finger {finger} ({}) on {} plants around {} (sigma x {}): {} evaluations, then {} \
         validation plants, on {} threads",
        tpgd::sim::lab::tune::kind_name(finger_config.controller.kind),
        budget.plants,
        plant_path.display(),
        a.sigma_scale,
        budget.evaluations(),
        budget.validation_plants,
        rayon::current_num_threads()
    );
    let bar = indicatif::ProgressBar::new(budget.evaluations() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} evaluations {elapsed} (eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let outcome =
        plant_tune::tune_on_fitted(&base, &ensemble, &finger_config, &options, &|_| bar.inc(1))?;
    bar.finish_and_clear();
    let origin = plant_path.display().to_string();
    println!("{}", outcome.summary(&origin));
    println!("{}", outcome.prediction.table());
    if let Some(dir) = &a.plots {
        let files = outcome.prediction.write_plots(
            dir,
            &format!("finger {finger}, predicted on the fitted plant"),
        )?;
        println!(
            "predicted responses: {} PNGs in {}",
            files.len(),
            dir.display()
        );
    }
    let fragment = outcome.fragment(&origin)?;
    let out_origin = out.display().to_string();
    tpgd::config::fragment::check(&base_text, &base_origin, &fragment, &out_origin)
        .context("the fragment does not merge into the daemon's configuration")?;
    std::fs::write(out, &fragment).with_context(|| format!("writing {}", out.display()))?;
    println!("config fragment for finger {finger}: {}", out.display());
    Ok(())
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Serve(args) => {
            serve::run(&args).context("tpg-sim serve")?;
        }
        Command::Experiment {
            preset,
            out,
            presets_dir,
            scenarios,
            controllers,
            no_plots,
            gain_scale,
        } => {
            let path = Preset::resolve(&preset, &presets_dir);
            let options = ExperimentOptions {
                scenarios,
                controllers,
                no_plots,
                quiet: false,
                gain_scale,
            };
            lab::experiment(&path, &out, &options)?;
        }
        Command::Robustness {
            preset,
            plants,
            seed,
            out,
            presets_dir,
            scenarios,
            controllers,
            no_plots,
        } => {
            let path = Preset::resolve(&preset, &presets_dir);
            let options = RobustnessOptions {
                plants,
                seed,
                select: ExperimentOptions {
                    scenarios,
                    controllers,
                    ..ExperimentOptions::default()
                },
            };
            robustness::robustness_cli(&path, &out, &options, !no_plots)?;
        }
        Command::Fit {
            record,
            out,
            finger,
            plot,
            starts,
            iterations,
            polish_iterations,
            search_windows,
            window_s,
            seed,
        } => {
            let options = FitOptions {
                finger,
                starts,
                iterations,
                polish_iterations,
                search_windows,
                window_s,
                seed,
                ..FitOptions::default()
            };
            let plot_path = plot.unwrap_or_else(|| out.with_extension("png"));
            let report =
                fit::fit_cli(&record, &out, Some(&plot_path), &options).context("tpg-sim fit")?;
            println!("{}", report.table());
            println!("wrote {} and {}", out.display(), plot_path.display());
        }
        Command::Tune {
            preset,
            controller,
            presets_dir,
            particles,
            iterations,
            out,
            plants,
            fitted,
        } => {
            let budget = particles.zip(iterations);
            if let Some(plant) = &fitted.plant {
                let path = Preset::resolve(
                    preset
                        .as_deref()
                        .unwrap_or(lab::plant_tune::DEFAULT_BASE_PRESET),
                    &presets_dir,
                );
                let Some(out) = out else {
                    anyhow::bail!("--out: tpg-sim tune --plant needs the fragment's path");
                };
                tune_plant(plant, &fitted, &path, &out, budget, plants)?;
                return Ok(());
            }
            let Some(controller) = controller else {
                anyhow::bail!("--controller: which kind to tune (or --plant for a fitted plant)");
            };
            let path = Preset::resolve(preset.as_deref().unwrap_or("paper"), &presets_dir);
            let text = tune::tune_cli(&path, controller.into(), budget, plants)?;
            if let Some(out) = out {
                std::fs::write(&out, &text)
                    .with_context(|| format!("writing {}", out.display()))?;
            }
            println!("{text}");
        }
    }
    Ok(())
}
