//! What the MCU sees: the plant behind a valve DAC, an encoder and two pressure ADCs.
//!
//! Per tick (docs/physics.md "What the MCU sees"):
//! 1. the 12-bit DAC code becomes the valve setpoint (volts) and the plant advances one period;
//! 2. the MCU samples: piston stroke → linkage → joint angle → encoder count (nearest count);
//!    chamber pressures → a first-order transducer lag (SPAU-P10R proxy: 3 ms rise) → seeded
//!    Gaussian noise and a fixed offset → volts → 12-bit ADC code, saturating at 0 and full scale;
//! 3. the host receives the sample taken `delay_ticks` periods earlier (default 1: "the MCU
//!    samples, the host sees it next tick", docs/architecture.md "Timing contract").
//!
//! Conversions come from [`tpg_control::calibration`], the same code the host uses to undo them.

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use super::{FingerPlant, PlantParams, SimError};
use tpg_control::calibration::{Calibration, CalibrationParams};
use tpg_protocol::{AdcCode, DacCode};

/// Longest supported feedback delay, ticks (the delay line is a fixed array).
pub const MAX_DELAY_TICKS: u32 = 8;

/// The simulated sensors' own behaviour (what the host does not know).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorParams {
    /// Standard deviation of the pressure noise, kPa. 1.0 ≈ 0.1 %FS, a third of the SPAU-P10R
    /// repeatability ±0.3 %FS taken as 3σ \[A\].
    pub pressure_noise_kpa: f64,
    /// Fixed zero error of sensor A (cap side), kPa. 0 \[A\]; the datasheet allows ±1.5 %FS.
    pub pressure_offset_a_kpa: f64,
    /// Fixed zero error of sensor B (rod side), kPa. 0 \[A\].
    pub pressure_offset_b_kpa: f64,
    /// Transducer 10–90 % rise time, ms, modelled as a first-order lag (τ = rise / ln 9).
    /// 3 ms (SPAU-P10R proxy) \[A\]; 0 disables the lag.
    pub pressure_rise_ms: f64,
    /// Ticks between the MCU's sample and the host seeing it, 0–8. 1 (docs/architecture.md).
    pub delay_ticks: u32,
    /// The two chamber sensors' cables swapped at the MCU: channel A carries the rod-side
    /// (chamber B) sensor and channel B the cap side. false. A wiring fault for the
    /// commissioning checks; the calibration cannot express it (swapping two equal
    /// `pressure_a` / `pressure_b` tables changes nothing).
    pub swap_pressure_channels: bool,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams {
            pressure_noise_kpa: 1.0,
            pressure_offset_a_kpa: 0.0,
            pressure_offset_b_kpa: 0.0,
            pressure_rise_ms: 3.0,
            delay_ticks: 1,
            swap_pressure_channels: false,
        }
    }
}

impl SensorParams {
    /// Checks every key (`sensors.…`).
    pub fn validate(&self) -> Result<(), SimError> {
        SimError::check(
            "sensors.pressure_noise_kpa",
            self.pressure_noise_kpa,
            (0.0..=100.0).contains(&self.pressure_noise_kpa),
            "0 ≤ σ ≤ 100 kPa",
        )?;
        for (path, v) in [
            ("sensors.pressure_offset_a_kpa", self.pressure_offset_a_kpa),
            ("sensors.pressure_offset_b_kpa", self.pressure_offset_b_kpa),
        ] {
            SimError::check(path, v, v.abs() <= 1000.0, "|offset| ≤ 1000 kPa")?;
        }
        SimError::check(
            "sensors.pressure_rise_ms",
            self.pressure_rise_ms,
            (0.0..=1000.0).contains(&self.pressure_rise_ms),
            "0 ≤ rise ≤ 1000 ms",
        )?;
        if self.delay_ticks > MAX_DELAY_TICKS {
            return Err(SimError::OutOfRange {
                path: "sensors.delay_ticks".into(),
                value: f64::from(self.delay_ticks),
                allowed: format!("0..={MAX_DELAY_TICKS}"),
            });
        }
        Ok(())
    }
}

/// One feedback sample as the MCU reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RawFeedback {
    /// Joint encoder count (2000 counts/rev by default).
    pub encoder_count: i32,
    /// Chamber A (cap side) pressure ADC code.
    pub pa_code: AdcCode,
    /// Chamber B (rod side) pressure ADC code.
    pub pb_code: AdcCode,
}

impl RawFeedback {
    /// This sample as a finger's fresh feedback with no status bits (what the MCU sends for a
    /// healthy finger), for the lab and the tests that drive a finger without the wire.
    pub fn fresh(self) -> tpg_control::finger::FingerFeedback {
        tpg_control::finger::FingerFeedback {
            encoder_count: self.encoder_count,
            pa_code: self.pa_code,
            pb_code: self.pb_code,
            status_bits: 0,
            fresh: true,
        }
    }
}

const RING: usize = MAX_DELAY_TICKS as usize + 1;

/// A finger as its MCU sees it: plant + quantised, noisy, delayed sensors. Deterministic for a
/// given seed; allocation-free per tick.
#[derive(Debug, Clone)]
pub struct SimFinger {
    plant: FingerPlant,
    cal: Calibration,
    rng: Pcg64Mcg,
    noise_kpa: f64,
    offset_kpa: [f64; 2],
    /// Lag filter: fraction of the previous filtered value kept each tick, e^{−T/τ}.
    lag_keep: f64,
    filtered_kpa: [f64; 2],
    ring: [RawFeedback; RING],
    head: usize,
    delay: usize,
    last_code: DacCode,
    swap_channels: bool,
}

impl SimFinger {
    /// Builds the plant and sensors; the RNG is seeded with `seed` (PCG-64 MCG).
    pub fn new(
        plant: &PlantParams,
        sensors: &SensorParams,
        calibration: &CalibrationParams,
        seed: u64,
    ) -> Result<Self, SimError> {
        sensors.validate()?;
        let plant = FingerPlant::new(plant)?;
        let cal = Calibration::new(calibration)?;
        let lag_keep = if sensors.pressure_rise_ms > 0.0 {
            let tau_s = sensors.pressure_rise_ms * 1e-3 / 9f64.ln();
            (-plant.period_s() / tau_s).exp()
        } else {
            0.0
        };
        let centre = cal.dac_from_volts(5.0);
        let mut finger = SimFinger {
            plant,
            cal,
            rng: Pcg64Mcg::seed_from_u64(seed),
            noise_kpa: sensors.pressure_noise_kpa,
            offset_kpa: [sensors.pressure_offset_a_kpa, sensors.pressure_offset_b_kpa],
            lag_keep,
            filtered_kpa: [0.0; 2],
            ring: [RawFeedback::default(); RING],
            head: 0,
            delay: sensors.delay_ticks as usize,
            last_code: centre,
            swap_channels: sensors.swap_pressure_channels,
        };
        finger.restart();
        Ok(finger)
    }

    /// Places the piston at rest at `x_mm` with vented chambers (see
    /// [`FingerPlant::set_position_mm`]) and refills the sensor lag and delay line with that
    /// state, as after an MCU that has been sampling a resting finger.
    pub fn set_position_mm(&mut self, x_mm: f64) -> Result<(), SimError> {
        self.plant.set_position_mm(x_mm)?;
        self.restart();
        Ok(())
    }

    /// Like [`SimFinger::set_position_mm`] with chambers at the held-piston equilibrium for a
    /// constant setpoint (see [`FingerPlant::set_rest_at_equilibrium`]).
    pub fn set_rest_at_equilibrium(&mut self, x_mm: f64, valve_v: f64) -> Result<(), SimError> {
        self.plant.set_rest_at_equilibrium(x_mm, valve_v)?;
        self.restart();
        Ok(())
    }

    fn restart(&mut self) {
        let (p1, p2) = self.plant.pressures_pa();
        let atm = self.plant.atm_pa();
        self.filtered_kpa = [(p1 - atm) * 1e-3, (p2 - atm) * 1e-3];
        self.last_code = self.cal.dac_from_volts(self.plant.state().valve_v);
        for i in 0..RING {
            self.ring[i] = self.sample();
        }
        self.head = 0;
    }

    /// Applies `valve_code` for one period and returns the feedback the host receives at the
    /// end of it: the MCU's sample from `delay_ticks` periods earlier (default: the state at the
    /// start of this period).
    pub fn tick(&mut self, valve_code: DacCode) -> RawFeedback {
        self.last_code = valve_code;
        self.plant.tick(self.cal.volts_from_dac(valve_code));
        let (p1, p2) = self.plant.pressures_pa();
        let atm = self.plant.atm_pa();
        let keep = self.lag_keep;
        for (f, p) in self.filtered_kpa.iter_mut().zip([p1, p2]) {
            *f = keep * *f + (1.0 - keep) * (p - atm) * 1e-3;
        }
        let s = self.sample();
        self.ring[self.head] = s;
        let out = self.ring[(self.head + RING - self.delay) % RING];
        self.head = (self.head + 1) % RING;
        out
    }

    /// One MCU sample of the current (filtered) state, drawing fresh noise.
    fn sample(&mut self) -> RawFeedback {
        let mut noise = [0.0; 2];
        if self.noise_kpa > 0.0 {
            for n in noise.iter_mut() {
                let z: f64 = self.rng.sample(StandardNormal);
                *n = self.noise_kpa * z;
            }
        }
        let pa = self.filtered_kpa[0] + self.offset_kpa[0] + noise[0];
        let pb = self.filtered_kpa[1] + self.offset_kpa[1] + noise[1];
        // Swapped cables: each sensor (with its own offset) lands on the other channel.
        let (pa, pb) = if self.swap_channels {
            (pb, pa)
        } else {
            (pa, pb)
        };
        RawFeedback {
            encoder_count: self.cal.counts_from_mm(self.plant.position_mm()),
            pa_code: self.cal.pressure_a().code(pa),
            pb_code: self.cal.pressure_b().code(pb),
        }
    }

    /// The physics behind the sensors (true state, for plots and metrics against the truth).
    pub fn plant(&self) -> &FingerPlant {
        &self.plant
    }

    /// Mutable access to the physics, e.g. to inject a disturbance; the sensor lag and delay
    /// line are not refilled.
    pub fn plant_mut(&mut self) -> &mut FingerPlant {
        &mut self.plant
    }

    /// The calibration the sensors encode with (the host's, unless a test chose otherwise).
    pub fn calibration(&self) -> &Calibration {
        &self.cal
    }

    /// The DAC code applied in the last tick.
    pub fn last_valve_code(&self) -> DacCode {
        self.last_code
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delay_line_returns_the_sample_from_delay_ticks_ago() {
        for delay in [0u32, 1, 3] {
            let sensors = SensorParams {
                pressure_noise_kpa: 0.0,
                pressure_rise_ms: 0.0,
                delay_ticks: delay,
                ..Default::default()
            };
            let mut f = SimFinger::new(
                &PlantParams::default(),
                &sensors,
                &CalibrationParams::default(),
                1,
            )
            .unwrap();
            f.set_position_mm(10.0).unwrap();
            let cal = f.calibration().clone();
            let mut truth = vec![cal.counts_from_mm(f.plant().position_mm())];
            let code = cal.dac_from_volts(9.0);
            for k in 0..60usize {
                let fb = f.tick(code);
                truth.push(cal.counts_from_mm(f.plant().position_mm()));
                let expect = truth[(k + 1).saturating_sub(delay as usize)];
                assert_eq!(fb.encoder_count, expect, "delay {delay}, tick {k}");
            }
            assert!(truth[60] > truth[0] + 10, "the piston moved");
        }
    }

    #[test]
    fn swapped_channels_carry_the_other_chambers_reading() {
        let quiet = SensorParams {
            pressure_noise_kpa: 0.0,
            pressure_rise_ms: 0.0,
            pressure_offset_a_kpa: 7.0,
            ..Default::default()
        };
        let swapped = SensorParams {
            swap_pressure_channels: true,
            ..quiet.clone()
        };
        let cal = CalibrationParams::default();
        let run = |s: &SensorParams| {
            let mut f = SimFinger::new(&PlantParams::default(), s, &cal, 1).unwrap();
            f.set_position_mm(30.0).unwrap();
            // Extending: the cap side fills, the rod side vents.
            let code = f.calibration().dac_from_volts(7.0);
            let mut fb = f.tick(code);
            for _ in 0..30 {
                fb = f.tick(code);
            }
            let c = f.calibration().clone();
            (c.pa_kpa(fb.pa_code), c.pb_kpa(fb.pb_code))
        };
        let (a, b) = run(&quiet);
        let (sa, sb) = run(&swapped);
        assert!(a > b + 100.0, "cap side fills: {a} {b}");
        // The same physics, channels exchanged (the offset travels with its sensor).
        assert_eq!((sa, sb), (b, a));
    }

    #[test]
    fn a_shut_off_supply_is_valid_and_moves_nothing() {
        let mut p = PlantParams::default();
        p.gas.supply_gauge_kpa = 0.0;
        p.validate().unwrap();
        p.gas.supply_gauge_kpa = -1.0;
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .starts_with("gas.supply_gauge_kpa"));
        p.gas.supply_gauge_kpa = 0.0;
        let cal = CalibrationParams::default();
        let mut f = SimFinger::new(&p, &SensorParams::default(), &cal, 1).unwrap();
        f.set_position_mm(30.0).unwrap();
        for v in [8.0, 2.0] {
            let code = f.calibration().dac_from_volts(v);
            for _ in 0..500 {
                f.tick(code);
            }
        }
        assert_eq!(f.plant().position_mm(), 30.0);
        let (p1, p2) = f.plant().pressures_pa();
        assert!((p1 - f.plant().atm_pa()).abs() < 1.0 && (p2 - f.plant().atm_pa()).abs() < 1.0);
    }

    #[test]
    fn rejects_long_delay() {
        let s = SensorParams {
            delay_ticks: 9,
            ..Default::default()
        };
        assert!(s
            .validate()
            .unwrap_err()
            .to_string()
            .contains("sensors.delay_ticks"));
    }
}
