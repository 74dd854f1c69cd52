//! `tpg-sim`: the simulated hardware and the offline lab.
//!
//! * `tpg-sim experiment --preset NAME --out DIR`: the paper's experiments (docs/lab.md);
//! * `tpg-sim tune --preset NAME --controller KIND`: tune one controller kind on the simulator
//!   (on the preset's plant ensemble, `[tune.ensemble]`);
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
    /// Tune every entry of one controller kind in a preset; print (and write) the TOML snippet.
    Tune {
        /// Preset name or path.
        #[arg(long, default_value = "paper")]
        preset: String,
        /// Which kind to tune.
        #[arg(long, value_enum)]
        controller: Kind,
        /// Directory of the named presets.
        #[arg(long, default_value = lab::DEFAULT_PRESET_DIR)]
        presets_dir: PathBuf,
        /// Override the preset's swarm size.
        #[arg(long, requires = "iterations")]
        particles: Option<usize>,
        /// Override the preset's swarm iterations.
        #[arg(long, requires = "particles")]
        iterations: Option<u64>,
        /// Also write the snippet to this file.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override the ensemble's plant count ([tune.ensemble] count; 0: the nominal plant).
        #[arg(long)]
        plants: Option<usize>,
    },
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
        } => {
            let path = Preset::resolve(&preset, &presets_dir);
            let budget = particles.zip(iterations);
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
