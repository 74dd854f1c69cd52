//! The offline lab: the paper's experiments (seed, section 5) on the simulated finger, with the
//! daemon's own [`Finger`](tpg_control::finger::Finger) and controllers, faster than real time and
//! deterministic (seeded sensor noise, no clock).
//!
//! `tpg-sim experiment --preset NAME --out DIR` ([`experiment`]) runs every (scenario,
//! controller) pair of a [`Preset`] on both cores and writes the output contract of issue 3:
//! * `DIR/metrics.csv`: `scenario,controller,iae,ise,itae,rise_s,settle_s,overshoot_mm,sse_mm,
//!   inside_bounds` (one row per pair; empty cells where a metric does not apply or was never
//!   reached);
//! * `DIR/samples-<scenario>-<controller>.csv`: every period of the run in the one sample schema
//!   ([`tpg_control::record`], docs/recording.md; `finger` is 0);
//! * PNG plots like the seed's figures: `displacement-<scenario>.png` (Figs. 7, 11),
//!   `error-<scenario>.png` with the ± prescribed bounds (Figs. 8, 12), `pressure-<scenario>.png`
//!   (the chamber pressure difference, Figs. 9, 13) and `indices-<scenario>.png` (IAE/ISE/ITAE
//!   bars, Fig. 10);
//! * `DIR/claims.csv` and the terminal: the metrics table and each of the paper's claims for
//!   ACRPPC-FOPID next to the ratio measured here ([`report::claims`]).
//!
//! Submodules: [`preset`] (the TOML schema), [`run`] (one closed-loop run), [`report`] (CSV,
//! tables, claims), [`tune`] (the robust tuner), [`ensemble`] (plant draws around the nominal
//! plant), [`robustness`] (`tpg-sim robustness`) and [`plant_tune`] (`tpg-sim tune --plant`: one
//! finger tuned on a fitted plant, the daemon's config fragment); the figures are drawn by [`crate::plots`],
//! the module the daemon's demo and `tpgctl plot` use too.

pub mod ensemble;
pub mod plant_tune;
pub mod preset;
pub mod report;
pub mod robustness;
mod robustness_plot;
pub mod run;
pub mod tune;

use std::path::{Path, PathBuf};

use rayon::prelude::*;

pub use preset::{Chambers, ControllerEntry, InitialState, Preset, Scenario};
pub use report::{claims, Claim, Verdict};
pub use run::{run_one, RunResult};

use crate::SimError;
use tpg_control::finger::FingerError;

/// Where the committed presets live (`config/presets/` of this source tree), used when no
/// directory is given.
pub const DEFAULT_PRESET_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/presets");

/// Why an experiment or a preset failed, naming the file or key.
#[derive(Debug, thiserror::Error)]
pub enum LabError {
    /// Reading or writing a file failed.
    #[error("{path}: {message}", path = path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        message: String,
    },
    /// A preset is not valid TOML for the schema.
    #[error("{path}: {message}", path = path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (line, column, key).
        message: String,
    },
    /// A key of the preset is out of range or inconsistent.
    #[error("{path}: {reason}")]
    Invalid {
        /// Key path, e.g. `scenario[1].duration_s`.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// A finger or controller parameter is out of range.
    #[error("{path}: {source}")]
    Finger {
        /// Where in the preset, e.g. `controller[2]`.
        path: String,
        /// The finger's error (with its own key path).
        source: FingerError,
    },
    /// A simulator parameter is out of range.
    #[error(transparent)]
    Sim(SimError),
    /// Drawing a plot failed.
    #[error("plot {path}: {message}", path = path.display())]
    Plot {
        /// The PNG.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
}

impl LabError {
    pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> Self {
        LabError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
}

/// What [`experiment`] should do besides running.
#[derive(Debug, Clone, Default)]
pub struct ExperimentOptions {
    /// Only these scenarios (empty: all).
    pub scenarios: Vec<String>,
    /// Only these controller entries (empty: all).
    pub controllers: Vec<String>,
    /// Skip the PNG plots.
    pub no_plots: bool,
    /// Do not draw a progress bar or print the tables (for tests).
    pub quiet: bool,
    /// Multiply Kp, Ki and Kd of every controller entry by this (None: as in the preset). The
    /// paper never states its output unit; `--gain-scale s` reads its gains as s volts per paper
    /// unit (docs/lab.md, "The paper's output unit").
    pub gain_scale: Option<f64>,
}

impl ExperimentOptions {
    /// The (scenario index, controller entry) pairs these options select from `preset`, in the
    /// preset's order; a selected name the preset does not have is refused, naming it and the
    /// names it has (`--scenario`, `--controller`).
    pub fn jobs<'p>(
        &self,
        preset: &'p Preset,
    ) -> Result<Vec<(usize, &'p ControllerEntry)>, LabError> {
        let selected =
            |list: &[String], name: &str| list.is_empty() || list.iter().any(|n| n == name);
        for (list, what, known) in [
            (
                &self.scenarios,
                "scenario",
                preset
                    .scenarios
                    .iter()
                    .map(|s| s.name.as_str())
                    .collect::<Vec<_>>(),
            ),
            (
                &self.controllers,
                "controller",
                preset.controllers.iter().map(|c| c.name.as_str()).collect(),
            ),
        ] {
            for n in list {
                if !known.contains(&n.as_str()) {
                    return Err(LabError::Invalid {
                        path: format!("--{what}"),
                        reason: format!(
                            "{n:?} is not in preset {:?} (it has: {})",
                            preset.name,
                            known.join(", ")
                        ),
                    });
                }
            }
        }
        let mut jobs = Vec::new();
        for (i, s) in preset.scenarios.iter().enumerate() {
            if !selected(&self.scenarios, &s.name) {
                continue;
            }
            for c in &preset.controllers {
                if c.runs_in(&s.name) && selected(&self.controllers, &c.name) {
                    jobs.push((i, c));
                }
            }
        }
        Ok(jobs)
    }
}

/// `preset` with Kp, Ki and Kd of every controller entry multiplied by `s` (> 0, finite), each
/// entry re-validated; errors name `--gain-scale` or the entry.
pub fn scale_gains(preset: &mut Preset, s: f64) -> Result<(), LabError> {
    if !(s.is_finite() && s > 0.0) {
        return Err(LabError::Invalid {
            path: "--gain-scale".into(),
            reason: format!("{s}: expected a finite factor > 0"),
        });
    }
    let period_s = preset.period_s();
    for (i, c) in preset.controllers.iter_mut().enumerate() {
        let f = &mut c.params.fopid;
        f.kp *= s;
        f.ki *= s;
        f.kd *= s;
        c.params.validate(period_s).map_err(|e| LabError::Finger {
            path: format!("controller[{i}] with --gain-scale {s}"),
            source: e.under("params").into(),
        })?;
    }
    Ok(())
}

/// Runs every selected (scenario, controller) pair of `preset` in parallel (rayon), recording
/// samples, in the preset's order. `on_done` is called after each run (from worker threads).
pub fn run_preset(
    preset: &Preset,
    options: &ExperimentOptions,
    on_done: &(dyn Fn(&RunResult) + Sync),
) -> Result<Vec<RunResult>, LabError> {
    let jobs = options.jobs(preset)?;
    jobs.par_iter()
        .map(|&(i, c)| {
            let r = run_one(preset, i, c, true)?;
            on_done(&r);
            Ok(r)
        })
        .collect()
}

/// Writes the output contract (module docs) for `results` into `out_dir` (created if needed).
pub fn write_outputs(
    preset: &Preset,
    results: &[RunResult],
    out_dir: &Path,
    plots: bool,
) -> Result<(), LabError> {
    std::fs::create_dir_all(out_dir).map_err(|e| LabError::io(out_dir, e))?;
    report::write_metrics_csv(&out_dir.join("metrics.csv"), results)?;
    for r in results {
        let path = out_dir.join(format!("samples-{}-{}.csv", r.scenario, r.controller));
        report::write_samples_csv(&path, &r.samples)?;
    }
    report::write_claims_csv(&out_dir.join("claims.csv"), &claims(results))?;
    if plots {
        draw_figures(preset, results, out_dir)?;
    }
    Ok(())
}

/// The legend text of a run: `<controller> (<kind as the paper writes it>)`.
pub fn run_label(r: &RunResult) -> String {
    format!("{} ({})", r.controller, crate::plots::kind_label(r.kind))
}

/// The plots of every scenario ([`crate::plots::figures`]) into `dir`.
pub fn draw_figures(preset: &Preset, results: &[RunResult], dir: &Path) -> Result<(), LabError> {
    for s in &preset.scenarios {
        let runs: Vec<&RunResult> = results.iter().filter(|r| r.scenario == s.name).collect();
        if runs.is_empty() {
            continue;
        }
        let title = if s.description.is_empty() {
            s.name.clone()
        } else {
            format!("{}: {}", s.name, s.description)
        };
        let labels: Vec<String> = runs.iter().map(|r| run_label(r)).collect();
        let plot_runs: Vec<crate::plots::PlotRun<'_>> = runs
            .iter()
            .zip(&labels)
            .map(|(r, label)| crate::plots::PlotRun {
                label,
                kind: Some(r.kind),
                records: &r.samples,
                metrics: Some(&r.metrics),
            })
            .collect();
        crate::plots::figures(dir, &s.name, &title, &plot_runs).map_err(|e| LabError::Plot {
            path: e.path,
            message: e.message,
        })?;
    }
    Ok(())
}

/// `tpg-sim experiment`: loads the preset, runs it with a progress bar, writes the outputs and
/// prints the metrics and claims tables. Returns the results.
pub fn experiment(
    preset_path: &Path,
    out_dir: &Path,
    options: &ExperimentOptions,
) -> Result<Vec<RunResult>, LabError> {
    let mut preset = Preset::load(preset_path)?;
    if let Some(s) = options.gain_scale {
        scale_gains(&mut preset, s)?;
    }
    let total = preset
        .pairs()
        .iter()
        .filter(|(s, c)| {
            (options.scenarios.is_empty() || options.scenarios.contains(&s.name))
                && (options.controllers.is_empty() || options.controllers.contains(&c.name))
        })
        .count();
    let bar = if options.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        let simulated_s: f64 = preset.scenarios.iter().map(|s| s.duration_s).sum();
        eprintln!(
            "preset {}: {} runs ({:.0} s of scenarios per controller)",
            preset.name, total, simulated_s
        );
        indicatif::ProgressBar::new(total as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} runs {elapsed} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    let results = run_preset(&preset, options, &|r| {
        bar.set_message(format!("{}/{}", r.scenario, r.controller));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let run_s = started.elapsed().as_secs_f64();
    write_outputs(&preset, &results, out_dir, !options.no_plots)?;
    if !options.quiet {
        let simulated: f64 = results
            .iter()
            .map(|r| r.metrics.samples as f64 * preset.period_s())
            .sum();
        println!("{}", report::metrics_table(&results));
        println!("{}", report::claims_table(&claims(&results)));
        println!(
            "{} runs, {:.1} s simulated in {:.2} s wall ({:.0}x real time on {} threads); \
             outputs in {}",
            results.len(),
            simulated,
            run_s,
            simulated / run_s.max(1e-9),
            rayon::current_num_threads(),
            out_dir.display()
        );
    }
    Ok(results)
}
