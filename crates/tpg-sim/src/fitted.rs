//! A fitted plant: what `tpg-sim fit` identified from a recording, as a file (`plant.toml`) that
//! `tpg-sim tune --plant` and `tpgctl commission` read.
//!
//! ```toml
//! [fit]                        # provenance and quality of the fit
//! record = "ident.csv"
//! finger = 0
//! rms_position_mm = 0.21
//! rms_pressure_kpa = 6.3
//! [plant]                      # a complete plant table, the schema of [[sim.fingers]] plant
//! ...
//! [sensors]                    # a complete sensor table (pressure_rise_ms = the fitted lag)
//! ...
//! [[parameter]]                # one per fitted parameter
//! key = "gas.supply_gauge_kpa" # dotted path under [plant], or "sensors.pressure_rise_ms"
//! value = 612.0
//! sigma = 4.1                  # 1σ, same unit
//! unit = "kPa"
//! ```
//!
//! The `[plant]` and `[sensors]` tables are the point estimate; each `[[parameter]]` repeats one
//! fitted value with its uncertainty, and [`FittedPlant::load`] refuses a file where the two
//! disagree. [`FittedPlant::sample`] draws plants around the estimate for a robust tuner: each
//! fitted parameter from N(value, σ), clipped to the range the simulator accepts for it
//! ([`FitKey::range`]); everything not fitted stays at the point estimate.

use std::path::{Path, PathBuf};

use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::{PlantParams, SensorParams};

/// A plant parameter the fitter identifies, with its key path, unit and valid range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FitKey {
    /// `gas.supply_gauge_kpa`.
    Supply,
    /// `piston.static_friction_n`.
    StaticFriction,
    /// `piston.coulomb_friction_n`.
    CoulombFriction,
    /// `piston.viscous_n_s_m`.
    Viscous,
    /// `piston.stribeck_velocity_m_s`.
    StribeckVelocity,
    /// `piston.moving_mass_kg`.
    MovingMass,
    /// `load.gravity_push_n`.
    Gravity,
    /// `load.external_push_n`.
    ExternalLoad,
    /// `valve.null_offset_v`.
    NullOffset,
    /// `valve.opening.offset_v[1]`: the setpoint offset at which the opening curve reaches its
    /// first point (1 % on the Festo curve). The valve model has no separate dead-zone key; this
    /// point is what expresses one (a larger value = a wider band around the null where the
    /// valve barely opens).
    DeadZone,
    /// `valve.leak_conductance_l_s_bar`.
    Leakage,
    /// `sensors.pressure_rise_ms`: the pressure transducers' lag.
    SensorLag,
}

impl FitKey {
    /// Every key, in the order `tpg-sim fit` reports them.
    pub const ALL: [FitKey; 12] = [
        FitKey::Supply,
        FitKey::StaticFriction,
        FitKey::CoulombFriction,
        FitKey::Viscous,
        FitKey::StribeckVelocity,
        FitKey::MovingMass,
        FitKey::Gravity,
        FitKey::ExternalLoad,
        FitKey::NullOffset,
        FitKey::DeadZone,
        FitKey::Leakage,
        FitKey::SensorLag,
    ];

    /// The dotted key path (under `[plant]`, or `sensors.…`).
    pub fn key(self) -> &'static str {
        match self {
            FitKey::Supply => "gas.supply_gauge_kpa",
            FitKey::StaticFriction => "piston.static_friction_n",
            FitKey::CoulombFriction => "piston.coulomb_friction_n",
            FitKey::Viscous => "piston.viscous_n_s_m",
            FitKey::StribeckVelocity => "piston.stribeck_velocity_m_s",
            FitKey::MovingMass => "piston.moving_mass_kg",
            FitKey::Gravity => "load.gravity_push_n",
            FitKey::ExternalLoad => "load.external_push_n",
            FitKey::NullOffset => "valve.null_offset_v",
            FitKey::DeadZone => "valve.opening.offset_v[1]",
            FitKey::Leakage => "valve.leak_conductance_l_s_bar",
            FitKey::SensorLag => "sensors.pressure_rise_ms",
        }
    }

    /// The key for a path, if it is one the fitter knows.
    pub fn from_key(key: &str) -> Option<FitKey> {
        FitKey::ALL.into_iter().find(|k| k.key() == key)
    }

    /// Unit of the value, as written in `[[parameter]] unit`.
    pub fn unit(self) -> &'static str {
        match self {
            FitKey::Supply => "kPa",
            FitKey::StaticFriction
            | FitKey::CoulombFriction
            | FitKey::Gravity
            | FitKey::ExternalLoad => "N",
            FitKey::Viscous => "N·s/m",
            FitKey::StribeckVelocity => "m/s",
            FitKey::MovingMass => "kg",
            FitKey::NullOffset | FitKey::DeadZone => "V",
            FitKey::Leakage => "l/(s·bar)",
            FitKey::SensorLag => "ms",
        }
    }

    /// The range the simulator accepts for this key on its own (the plant's and sensors'
    /// `validate`); the couplings (static ≥ Coulomb friction, leak ≤ full conductance, the
    /// opening curve increasing) are applied by [`FitKey::set_clipped`].
    pub fn range(self) -> (f64, f64) {
        match self {
            FitKey::Supply => (1.0, 1000.0),
            FitKey::StaticFriction | FitKey::CoulombFriction => (0.0, 1e5),
            FitKey::Viscous => (0.0, 1e6),
            FitKey::StribeckVelocity => (1e-5, 10.0),
            FitKey::MovingMass => (1e-3, 1000.0),
            FitKey::Gravity | FitKey::ExternalLoad => (-1e5, 1e5),
            FitKey::NullOffset => (-1.0, 1.0),
            FitKey::DeadZone => (1e-3, 10.0),
            FitKey::Leakage => (0.0, 1000.0),
            FitKey::SensorLag => (0.0, 1000.0),
        }
    }

    /// The value of this key in `plant` / `sensors` (NaN for a dead zone on an opening curve
    /// with fewer than 3 points).
    pub fn get(self, plant: &PlantParams, sensors: &SensorParams) -> f64 {
        match self {
            FitKey::Supply => plant.gas.supply_gauge_kpa,
            FitKey::StaticFriction => plant.piston.static_friction_n,
            FitKey::CoulombFriction => plant.piston.coulomb_friction_n,
            FitKey::Viscous => plant.piston.viscous_n_s_m,
            FitKey::StribeckVelocity => plant.piston.stribeck_velocity_m_s,
            FitKey::MovingMass => plant.piston.moving_mass_kg,
            FitKey::Gravity => plant.load.gravity_push_n,
            FitKey::ExternalLoad => plant.load.external_push_n,
            FitKey::NullOffset => plant.valve.null_offset_v,
            FitKey::DeadZone => match plant.valve.opening.offset_v.get(1..3) {
                Some(_) => plant.valve.opening.offset_v[1],
                None => f64::NAN,
            },
            FitKey::Leakage => plant.valve.leak_conductance_l_s_bar,
            FitKey::SensorLag => sensors.pressure_rise_ms,
        }
    }

    /// Sets this key to `value` clipped to [`FitKey::range`] and to the couplings with the
    /// other keys: static friction is raised to at least the Coulomb friction (whichever of
    /// the two is set), the leak to at most the full conductance, the dead-zone point kept
    /// strictly between its neighbours on the opening curve. A non-finite value leaves the key
    /// as it was.
    pub fn set_clipped(self, plant: &mut PlantParams, sensors: &mut SensorParams, value: f64) {
        if !value.is_finite() {
            return;
        }
        let (lo, hi) = self.range();
        let v = value.clamp(lo, hi);
        match self {
            FitKey::Supply => plant.gas.supply_gauge_kpa = v,
            FitKey::StaticFriction => {
                plant.piston.static_friction_n = v.max(plant.piston.coulomb_friction_n)
            }
            FitKey::CoulombFriction => {
                plant.piston.coulomb_friction_n = v;
                plant.piston.static_friction_n = plant.piston.static_friction_n.max(v);
            }
            FitKey::Viscous => plant.piston.viscous_n_s_m = v,
            FitKey::StribeckVelocity => plant.piston.stribeck_velocity_m_s = v,
            FitKey::MovingMass => plant.piston.moving_mass_kg = v,
            FitKey::Gravity => plant.load.gravity_push_n = v,
            FitKey::ExternalLoad => plant.load.external_push_n = v,
            FitKey::NullOffset => plant.valve.null_offset_v = v,
            FitKey::DeadZone => {
                let x = &mut plant.valve.opening.offset_v;
                if x.len() >= 3 {
                    let gap = 1e-3 * x[2];
                    x[1] = v.clamp(gap, x[2] - gap);
                }
            }
            FitKey::Leakage => {
                plant.valve.leak_conductance_l_s_bar = v.min(plant.valve.sonic_conductance_l_s_bar)
            }
            FitKey::SensorLag => sensors.pressure_rise_ms = v,
        }
    }
}

/// `[fit]`: where the fit came from and how well it replays the record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitInfo {
    /// The recording the plant was fitted to (as given on the command line).
    pub record: String,
    /// The finger of the recording.
    pub finger: usize,
    /// RMS of recorded − simulated position over the replayed windows, mm.
    pub rms_position_mm: f64,
    /// RMS of recorded − simulated chamber pressure (both chambers), kPa.
    pub rms_pressure_kpa: f64,
}

/// One `[[parameter]]`: a fitted value and its 1σ uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FittedParameter {
    /// Dotted key path under `[plant]`, or `sensors.pressure_rise_ms` ([`FitKey::key`]).
    pub key: String,
    /// The fitted value (equal to the one in `[plant]` / `[sensors]`).
    pub value: f64,
    /// 1σ uncertainty, same unit, ≥ 0.
    pub sigma: f64,
    /// Unit ([`FitKey::unit`]).
    pub unit: String,
}

/// A `plant.toml` file (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FittedPlant {
    /// Provenance and quality.
    pub fit: FitInfo,
    /// The complete fitted plant.
    pub plant: PlantParams,
    /// The complete sensor table.
    pub sensors: SensorParams,
    /// The fitted parameters with their uncertainties.
    #[serde(rename = "parameter", default)]
    pub parameters: Vec<FittedParameter>,
}

/// Why a `plant.toml` could not be read or written: names the file and the key (and the line
/// where it can).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FittedError {
    /// Reading or writing the file failed.
    #[error("{path}: {message}", path = path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        message: String,
    },
    /// Not TOML, or not the schema (the parser's message names the line, column and key).
    #[error("{path}: {message}", path = path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A key has a value the simulator or the schema refuses.
    #[error("{path}{at}: {key}: {reason}", path = path.display(),
        at = line.map(|l| format!(" line {l}")).unwrap_or_default())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// 1-based line of the offending table, when known.
        line: Option<usize>,
        /// Key path, e.g. `plant.piston.moving_mass_kg` or `parameter[2].sigma`.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

/// Relative tolerance between a `[[parameter]] value` and the table value it repeats (the file
/// is written with full precision, so only hand edits differ).
const VALUE_MATCH_REL: f64 = 1e-9;

impl FittedPlant {
    /// Reads and checks a `plant.toml`: the TOML schema, the plant and sensor tables as the
    /// simulator validates them, and every `[[parameter]]` (a known key, a finite value equal
    /// to the table's, a finite σ ≥ 0, the key's unit, no key twice).
    pub fn load(path: &Path) -> Result<FittedPlant, FittedError> {
        let text = std::fs::read_to_string(path).map_err(|e| FittedError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// [`FittedPlant::load`] on text already read; `path` only names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<FittedPlant, FittedError> {
        let fitted: FittedPlant = toml::from_str(text).map_err(|e| FittedError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        })?;
        fitted.check().map_err(|(key, line_of, reason)| {
            let line = match line_of {
                LineOf::Key => key_line(text, &key),
                LineOf::Parameter(i) => table_line(text, "[[parameter]]", i),
            };
            FittedError::Invalid {
                path: path.to_path_buf(),
                line,
                key,
                reason,
            }
        })?;
        Ok(fitted)
    }

    fn check(&self) -> Result<(), (String, LineOf, String)> {
        self.plant
            .validate()
            .map_err(|e| split_sim_error(e, "plant"))?;
        self.sensors
            .validate()
            .map_err(|e| split_sim_error(e, ""))?;
        let f = &self.fit;
        for (key, v) in [
            ("fit.rms_position_mm", f.rms_position_mm),
            ("fit.rms_pressure_kpa", f.rms_pressure_kpa),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err((
                    key.into(),
                    LineOf::Key,
                    format!("{v}: expected a finite value ≥ 0"),
                ));
            }
        }
        let mut seen = Vec::new();
        for (i, p) in self.parameters.iter().enumerate() {
            let at = LineOf::Parameter(i);
            let err =
                |field: &str, reason: String| Err((format!("parameter[{i}].{field}"), at, reason));
            let Some(k) = FitKey::from_key(&p.key) else {
                let known: Vec<&str> = FitKey::ALL.iter().map(|k| k.key()).collect();
                return err(
                    "key",
                    format!(
                        "{:?} is not a fitted parameter (known: {})",
                        p.key,
                        known.join(", ")
                    ),
                );
            };
            if seen.contains(&k) {
                return err("key", format!("{:?} appears twice", p.key));
            }
            seen.push(k);
            let table = k.get(&self.plant, &self.sensors);
            let where_ = if k == FitKey::SensorLag {
                p.key.clone()
            } else {
                format!("plant.{}", p.key)
            };
            if !(p.value.is_finite()
                && (p.value - table).abs() <= VALUE_MATCH_REL * table.abs().max(1e-12))
            {
                return err(
                    "value",
                    format!("{} differs from {where_} = {table}", p.value),
                );
            }
            if !(p.sigma.is_finite() && p.sigma >= 0.0) {
                return err("sigma", format!("{}: expected a finite 1σ ≥ 0", p.sigma));
            }
            if p.unit != k.unit() {
                return err(
                    "unit",
                    format!("{:?}: {} is in {:?}", p.unit, p.key, k.unit()),
                );
            }
        }
        Ok(())
    }

    /// Writes the file (module docs' layout), naming `path` on failure.
    pub fn save(&self, path: &Path) -> Result<(), FittedError> {
        let text = self.to_toml().map_err(|message| FittedError::Io {
            path: path.to_path_buf(),
            message,
        })?;
        std::fs::write(path, text).map_err(|e| FittedError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// The file's text.
    pub fn to_toml(&self) -> Result<String, String> {
        toml::to_string(self).map_err(|e| e.to_string())
    }

    /// The σ of `key`, if it was fitted.
    pub fn sigma(&self, key: FitKey) -> Option<f64> {
        self.parameters
            .iter()
            .find(|p| p.key == key.key())
            .map(|p| p.sigma)
    }

    /// A plant drawn around the fit: each fitted parameter of `[plant]` from N(value, σ)
    /// clipped to its valid range and couplings ([`FitKey::set_clipped`]); the rest as fitted.
    pub fn sample(&self, rng: &mut impl Rng) -> PlantParams {
        self.sample_with_sensors(rng).0
    }

    /// [`FittedPlant::sample`] together with the sensor table, whose fitted lag is drawn the
    /// same way. The plant keys are drawn in [`FitKey::ALL`] order, so a seeded `rng` gives the
    /// same plant whichever of the two is called.
    pub fn sample_with_sensors(&self, rng: &mut impl Rng) -> (PlantParams, SensorParams) {
        let mut plant = self.plant.clone();
        let mut sensors = self.sensors.clone();
        for k in FitKey::ALL {
            let Some(p) = self.parameters.iter().find(|p| p.key == k.key()) else {
                continue;
            };
            let v = match Normal::new(p.value, p.sigma) {
                Ok(n) if p.sigma > 0.0 => n.sample(rng),
                _ => p.value,
            };
            k.set_clipped(&mut plant, &mut sensors, v);
        }
        (plant, sensors)
    }
}

/// Where a check failure sits in the file.
#[derive(Debug, Clone, Copy)]
enum LineOf {
    /// The line of the dotted key itself (or of its table).
    Key,
    /// The `n`-th `[[parameter]]` table.
    Parameter(usize),
}

/// The simulator's error as (key under `prefix`, where, reason).
fn split_sim_error(e: crate::SimError, prefix: &str) -> (String, LineOf, String) {
    let join = |path: &str| {
        if prefix.is_empty() {
            path.to_string()
        } else {
            format!("{prefix}.{path}")
        }
    };
    match e {
        crate::SimError::OutOfRange {
            path,
            value,
            allowed,
        } => (
            join(&path),
            LineOf::Key,
            format!("{value}: expected {allowed}"),
        ),
        crate::SimError::Invalid { path, reason } => (join(&path), LineOf::Key, reason),
        other => (prefix.to_string(), LineOf::Key, other.to_string()),
    }
}

/// 1-based line of the dotted `key` (e.g. `plant.valve.opening.offset_v[1]`): the line that sets
/// its last part inside its table, else the table's header.
fn key_line(text: &str, key: &str) -> Option<usize> {
    let (table, leaf) = key.rsplit_once('.').unwrap_or(("", key));
    let leaf = leaf.split('[').next().unwrap_or(leaf);
    let mut current = String::new();
    let mut header = None;
    for (i, l) in text.lines().enumerate() {
        let l = l.trim();
        if let Some(name) = l.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
            current = name.trim_matches(['[', ']']).to_string();
            if current == table {
                header = Some(i + 1);
            }
            continue;
        }
        if current == table {
            if let Some(rest) = l.strip_prefix(leaf) {
                if rest.trim_start().starts_with('=') {
                    return Some(i + 1);
                }
            }
        }
    }
    header
}

/// 1-based line of the `n`-th line that is exactly `header` (after trimming), if any.
fn table_line(text: &str, header: &str, n: usize) -> Option<usize> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| l.trim() == header)
        .nth(n)
        .map(|(i, _)| i + 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    fn example() -> FittedPlant {
        let mut plant = PlantParams::default();
        plant.gas.supply_gauge_kpa = 612.0;
        plant.piston.moving_mass_kg = 2.0;
        let sensors = SensorParams::default();
        let parameters = FitKey::ALL
            .iter()
            .map(|&k| FittedParameter {
                key: k.key().into(),
                value: k.get(&plant, &sensors),
                sigma: 0.05 * k.get(&plant, &sensors).abs(),
                unit: k.unit().into(),
            })
            .collect();
        FittedPlant {
            fit: FitInfo {
                record: "ident.csv".into(),
                finger: 1,
                rms_position_mm: 0.21,
                rms_pressure_kpa: 6.3,
            },
            plant,
            sensors,
            parameters,
        }
    }

    fn fixture_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/fitted-plant.toml")
    }

    #[test]
    fn save_and_load_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("plant.toml");
        let f = example();
        f.save(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("[fit]") && text.contains("[[parameter]]"),
            "{text}"
        );
        assert!(
            text.contains("[plant.gas]") && text.contains("[sensors]"),
            "{text}"
        );
        assert_eq!(FittedPlant::load(&path).unwrap(), f);
    }

    #[test]
    fn the_example_fixture_loads() {
        let f = FittedPlant::load(&fixture_path()).unwrap();
        assert_eq!(f.parameters.len(), FitKey::ALL.len());
        for k in FitKey::ALL {
            assert!(f.sigma(k).is_some(), "{}", k.key());
        }
    }

    fn err_of(text: &str) -> String {
        FittedPlant::parse(text, Path::new("plant.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn errors_name_the_key_and_line() {
        let good = example().to_toml().unwrap();
        // Parse error: the parser names the line.
        let e = err_of(&good.replace("finger = 1", "finger = \"one\""));
        assert!(e.starts_with("plant.toml: ") && e.contains("line"), "{e}");
        // Unknown key.
        let e = err_of(&good.replace("[fit]\n", "[fit]\nwindows = 3\n"));
        assert!(e.contains("windows"), "{e}");
        // A plant value the simulator refuses: the table's line and the full key path.
        let bad = good.replace("moving_mass_kg = 2.0", "moving_mass_kg = -2.0");
        let e = err_of(&bad);
        let line = 1 + bad
            .lines()
            .position(|l| l.starts_with("moving_mass_kg"))
            .unwrap();
        assert!(
            e.contains(&format!("line {line}: plant.piston.moving_mass_kg")),
            "{e}"
        );
        let bad = good.replace("pressure_rise_ms = 3.0", "pressure_rise_ms = -3.0");
        let line = 1 + bad
            .lines()
            .position(|l| l.starts_with("pressure_rise_ms"))
            .unwrap();
        let e = err_of(&bad);
        assert!(
            e.contains(&format!("line {line}: sensors.pressure_rise_ms")),
            "{e}"
        );
        // Parameter errors: which one, which field, its line.
        let mut f = example();
        f.parameters[3].sigma = -1.0;
        let text = f.to_toml().unwrap();
        let e = err_of(&text);
        let want = table_line(&text, "[[parameter]]", 3).unwrap();
        assert!(
            e.contains(&format!("line {want}: parameter[3].sigma")),
            "{e}"
        );
        let mut f = example();
        f.parameters[0].value += 1.0;
        let e = err_of(&f.to_toml().unwrap());
        assert!(
            e.contains("parameter[0].value") && e.contains("plant.gas.supply_gauge_kpa"),
            "{e}"
        );
        let mut f = example();
        f.parameters[1].key = "piston.mass_kg".into();
        let e = err_of(&f.to_toml().unwrap());
        assert!(
            e.contains("parameter[1].key") && e.contains("piston.mass_kg"),
            "{e}"
        );
        let mut f = example();
        f.parameters[2].key = f.parameters[1].key.clone();
        f.parameters[2].value = f.parameters[1].value;
        assert!(err_of(&f.to_toml().unwrap()).contains("appears twice"));
        let mut f = example();
        f.parameters[0].unit = "bar".into();
        assert!(err_of(&f.to_toml().unwrap()).contains("parameter[0].unit"));
        let mut f = example();
        f.fit.rms_position_mm = f64::NAN;
        assert!(err_of(&f.to_toml().unwrap()).contains("fit.rms_position_mm"));
        let e = FittedPlant::load(Path::new("/nonexistent/plant.toml")).unwrap_err();
        assert!(
            e.to_string().starts_with("/nonexistent/plant.toml: "),
            "{e}"
        );
    }

    #[test]
    fn sample_draws_around_the_fit_within_valid_ranges() {
        let mut f = example();
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        // Unknown σ = 0: the point estimate exactly.
        for p in &mut f.parameters {
            p.sigma = 0.0;
        }
        assert_eq!(f.sample(&mut rng), f.plant);
        // Mean and spread of the supply draws follow N(612, 4.1).
        let mut f = example();
        for p in &mut f.parameters {
            p.sigma = match p.key.as_str() {
                "gas.supply_gauge_kpa" => 4.1,
                // Huge σ: clipping must keep every draw valid.
                "valve.null_offset_v" => 5.0,
                "piston.static_friction_n" | "piston.coulomb_friction_n" => 40.0,
                "valve.opening.offset_v[1]" => 2.0,
                "sensors.pressure_rise_ms" => 3.0,
                _ => p.sigma,
            };
        }
        let n = 2000;
        let mut sum = 0.0;
        let mut sum2 = 0.0;
        let mut lag_changed = false;
        for _ in 0..n {
            let (p, s) = f.sample_with_sensors(&mut rng);
            p.validate().unwrap();
            s.validate().unwrap();
            assert!(p.valve.null_offset_v.abs() <= 1.0);
            assert!(p.piston.static_friction_n >= p.piston.coulomb_friction_n);
            lag_changed |= s.pressure_rise_ms != f.sensors.pressure_rise_ms;
            // Keys not fitted stay as fitted.
            assert_eq!(p.cylinder, f.plant.cylinder);
            sum += p.gas.supply_gauge_kpa;
            sum2 += p.gas.supply_gauge_kpa * p.gas.supply_gauge_kpa;
        }
        let mean = sum / n as f64;
        let sd = (sum2 / n as f64 - mean * mean).sqrt();
        assert!((mean - 612.0).abs() < 0.5, "{mean}");
        assert!((sd - 4.1).abs() < 0.3, "{sd}");
        assert!(lag_changed);
        // The same seed gives the same plant from either entry point.
        let a = f.sample(&mut Pcg64Mcg::seed_from_u64(3));
        let b = f.sample_with_sensors(&mut Pcg64Mcg::seed_from_u64(3)).0;
        assert_eq!(a, b);
    }

    #[test]
    fn keys_read_and_write_their_fields() {
        for k in FitKey::ALL {
            let mut p = PlantParams::default();
            let mut s = SensorParams::default();
            let v0 = k.get(&p, &s);
            let target = v0 * 1.5 + 0.1;
            k.set_clipped(&mut p, &mut s, target);
            assert!((k.get(&p, &s) - target).abs() < 1e-12, "{}", k.key());
            assert_eq!(FitKey::from_key(k.key()), Some(k));
            p.validate().unwrap();
        }
        let mut p = PlantParams::default();
        let mut s = SensorParams::default();
        FitKey::CoulombFriction.set_clipped(&mut p, &mut s, 80.0);
        assert_eq!(p.piston.static_friction_n, 80.0);
        FitKey::StaticFriction.set_clipped(&mut p, &mut s, 10.0);
        assert_eq!(p.piston.static_friction_n, 80.0);
        FitKey::DeadZone.set_clipped(&mut p, &mut s, 3.0);
        assert!(p.valve.opening.offset_v[1] < p.valve.opening.offset_v[2]);
        p.validate().unwrap();
    }
}
