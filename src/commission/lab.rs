//! The wizard's [`Lab`]: the simulator's fitter (`tpg-sim fit`, [`crate::sim::fit`]) and the
//! tuner on a fitted plant (`tpg-sim tune --plant`, [`crate::sim::lab::plant_tune`]), called as
//! library functions with the same defaults as the commands.

use std::path::Path;

use super::{FitSummary, Lab, PredictedFigures, StepFailure, TuneSummary};
use crate::finger::FingerConfig;
use crate::sim::fit::{self, FitOptions};
use crate::sim::fitted::FittedPlant;
use crate::sim::lab::plant_tune::{self, Budget, FittedEnsemble, PlantTuneOptions};
use crate::sim::lab::Preset;

/// The tuner's base preset (scenarios, objective, robust spread): the daemon's own, embedded so
/// that an installed tpgctl does not need the source tree.
const TPGD_DEFAULT_PRESET: &str = include_str!("../../config/presets/tpgd-default.toml");

/// How much the tuner searches and validates (`tpgctl commission --budget`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabBudget {
    /// `Budget::SMALL`: minutes per finger (CI's end-to-end test).
    Small,
    /// `Budget::RIG`: the better part of an hour per finger, for a real rig.
    Rig,
}

impl LabBudget {
    /// The tuner's budget.
    pub fn budget(self) -> Budget {
        match self {
            LabBudget::Small => Budget::SMALL,
            LabBudget::Rig => Budget::RIG,
        }
    }
}

/// The fitter and the tuner of the simulator.
#[derive(Debug, Clone)]
pub struct SimLab {
    /// Search and validation size.
    pub budget: LabBudget,
    /// Factor on the fit's σ for the tuning ensemble (`tpg-sim tune --plant --sigma-scale`):
    /// a fit's σ says nothing of the model's own error, so the ensemble is wider.
    pub sigma_scale: f64,
}

impl SimLab {
    /// With `budget` and the tuner's default σ factor (2).
    pub fn new(budget: LabBudget) -> Self {
        Self {
            budget,
            sigma_scale: 2.0,
        }
    }
}

impl Lab for SimLab {
    fn fit(&self, finger: usize, record: &Path, plant: &Path) -> Result<FitSummary, StepFailure> {
        let opts = FitOptions {
            finger: Some(finger),
            ..FitOptions::default()
        };
        let plot = plant.with_extension("png");
        let r = fit::fit_cli(record, plant, Some(&plot), &opts)
            .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
        Ok(FitSummary {
            plant: plant.to_path_buf(),
            table: format!("{}\nplot: {}", r.table().trim_end(), plot.display()),
            rms_position_mm: r.rms_position_mm,
            rms_pressure_kpa: r.rms_pressure_kpa,
        })
    }

    fn tune(
        &self,
        finger: usize,
        plant: &Path,
        config: &FingerConfig,
        dir: &Path,
    ) -> Result<TuneSummary, StepFailure> {
        let err = |e: &dyn std::fmt::Display| StepFailure::finger(finger, e.to_string());
        let fitted = FittedPlant::load(plant).map_err(|e| err(&e))?;
        let ensemble = FittedEnsemble::new(&fitted, self.sigma_scale).map_err(|e| err(&e))?;
        let base = Preset::from_toml_str(
            TPGD_DEFAULT_PRESET,
            Path::new("config/presets/tpgd-default.toml"),
        )
        .map_err(|e| err(&e))?;
        let options = PlantTuneOptions {
            finger,
            budget: self.budget.budget(),
            ..PlantTuneOptions::default()
        };
        let outcome = plant_tune::tune_on_fitted(&base, &ensemble, config, &options, &|_| {})
            .map_err(|e| err(&e))?;
        let origin = plant.display().to_string();
        let fragment = outcome.fragment(&origin).map_err(|e| err(&e))?;
        let plots = outcome
            .prediction
            .write_plots(dir, &format!("finger {finger} on its fitted plant"))
            .map_err(|e| err(&e))?;
        let predicted = outcome
            .prediction
            .runs
            .iter()
            .map(|r| PredictedFigures {
                scenario: r.scenario.clone(),
                gains: r.label.clone(),
                iae_mm_s: r.metrics.iae,
                worst_z: r.metrics.peak_abs_z,
                fault: match (&r.fault, r.limit_cycle_t_s) {
                    (Some(f), _) => Some(f.clone()),
                    (None, Some(t)) => Some(format!("limit cycle from {t:.2} s")),
                    _ => None,
                },
            })
            .collect();
        Ok(TuneSummary {
            fragment,
            summary: outcome.summary(&origin),
            prediction_table: outcome.prediction.table(),
            predicted,
            plots,
        })
    }
}
