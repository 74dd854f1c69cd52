//! Identification records from the lab: the daemon's [`Finger`] runs an identification
//! experiment on a simulated finger whose plant the fitter is not told, and every period becomes
//! a row of the ordinary recording ([`SampleRecord`], one row per period, `valve_v` = the
//! setpoint sent), exactly what `tpgctl identify` records through the daemon on a rig.
//!
//! The experiment ([`IdentPlan`], the shape issue 12 asks of `tpgctl identify`), all inside the
//! stroke's middle so the end stops are not needed:
//! 1. closed-loop steps both ways at several amplitudes about `centre_mm`;
//! 2. short open-loop valve pulses of both signs at several amplitudes, each from a closed-loop
//!    hold at the centre, with the valve at 5 V before and after (what the piston does at the
//!    electrical centre shows the null offset and the leakage);
//! 3. one longer open-loop rest at 5 V (the drift that the null offset and leakage cause);
//! 4. a slow closed-loop chirp: sine segments of rising frequency, each a whole number of
//!    periods so the reference is continuous.
//!
//! A fault of the finger (a following error on a far plant) does not spoil the record: the
//! fitter only uses the valve setpoints and the sensors. The next closed-loop phase resets the
//! fault and carries on.

use tpg_control::finger::{Finger, FingerConfig, FingerState};
use tpg_control::record::SampleRecord;
use tpg_control::reference::{Reference, Segment, SegmentShape};

use crate::{PlantParams, SensorParams, SimError, SimFinger};

/// The identification experiment (module docs). Times in s, positions in mm, volts about 5 V.
#[derive(Debug, Clone, PartialEq)]
pub struct IdentPlan {
    /// Where the finger is held between the parts, mm. 37.5 (mid-stroke).
    pub centre_mm: f64,
    /// Step amplitudes: centre → centre + a → centre − a → centre for each. 4, 8, 14 mm.
    pub step_amplitudes_mm: Vec<f64>,
    /// How long each step level is held, s. 1.0.
    pub step_hold_s: f64,
    /// Open-loop pulse heights about 5 V, each applied with both signs. 0.8, 1.4, 2.2 V.
    pub pulse_v: Vec<f64>,
    /// Pulse length, s. 0.05.
    pub pulse_s: f64,
    /// Open-loop time at 5 V before and after each pulse, s. 0.1 / 0.3.
    pub pulse_rest_s: (f64, f64),
    /// Closed-loop hold at the centre before each pulse, s. 0.6.
    pub pulse_hold_s: f64,
    /// The long open-loop rest at 5 V, s. 1.5.
    pub drift_s: f64,
    /// Chirp amplitude, mm. 8.
    pub chirp_amplitude_mm: f64,
    /// Chirp frequencies, Hz, one segment each (whole periods, at least 1 s). 0.3 … 3 Hz.
    pub chirp_hz: Vec<f64>,
}

impl Default for IdentPlan {
    fn default() -> Self {
        IdentPlan {
            centre_mm: 37.5,
            step_amplitudes_mm: vec![4.0, 8.0, 14.0],
            step_hold_s: 1.0,
            pulse_v: vec![0.8, 1.4, 2.2],
            pulse_s: 0.05,
            pulse_rest_s: (0.1, 0.3),
            pulse_hold_s: 0.6,
            drift_s: 1.5,
            chirp_amplitude_mm: 8.0,
            chirp_hz: vec![0.3, 0.6, 1.0, 1.6, 2.5],
        }
    }
}

/// One part of the experiment.
#[derive(Debug, Clone, PartialEq)]
enum Phase {
    /// The finger tracks `reference` (from the phase's start) for `duration_s`.
    Closed {
        reference: Reference,
        duration_s: f64,
    },
    /// The valve is held at `valve_v` for `duration_s`, the finger idle.
    Open { valve_v: f64, duration_s: f64 },
}

impl IdentPlan {
    fn phases(&self) -> Vec<Phase> {
        let c = self.centre_mm;
        let hold = |position_mm: f64, duration_s: f64| Phase::Closed {
            reference: Reference::Hold { position_mm },
            duration_s,
        };
        let mut out = vec![hold(c, 0.5)];
        for &a in &self.step_amplitudes_mm {
            for p in [c + a, c - a, c] {
                out.push(hold(p, self.step_hold_s));
            }
        }
        for &v in &self.pulse_v {
            for s in [1.0, -1.0] {
                out.push(hold(c, self.pulse_hold_s));
                out.push(Phase::Open {
                    valve_v: 5.0,
                    duration_s: self.pulse_rest_s.0,
                });
                out.push(Phase::Open {
                    valve_v: 5.0 + s * v,
                    duration_s: self.pulse_s,
                });
                out.push(Phase::Open {
                    valve_v: 5.0,
                    duration_s: self.pulse_rest_s.1,
                });
            }
        }
        out.push(hold(c, self.pulse_hold_s));
        out.push(Phase::Open {
            valve_v: 5.0,
            duration_s: self.drift_s,
        });
        out.push(hold(c, 1.0));
        let segments: Vec<Segment> = self
            .chirp_hz
            .iter()
            .map(|&f| {
                let periods = f.ceil().max(1.0);
                Segment {
                    duration_s: periods / f,
                    shape: SegmentShape::Sine {
                        amplitude_mm: self.chirp_amplitude_mm,
                        offset_mm: c,
                        frequency_hz: f,
                    },
                }
            })
            .collect();
        let chirp_s: f64 = segments.iter().map(|s| s.duration_s).sum();
        out.push(Phase::Closed {
            reference: Reference::Sequence(segments),
            duration_s: chirp_s,
        });
        out.push(hold(c, 0.5));
        out
    }

    /// Length of the experiment, s.
    pub fn duration_s(&self) -> f64 {
        self.phases()
            .iter()
            .map(|p| match p {
                Phase::Closed { duration_s, .. } | Phase::Open { duration_s, .. } => *duration_s,
            })
            .sum()
    }
}

/// Runs `plan` with the daemon's finger (`config`, at the plant's period) on a [`SimFinger`]
/// built from `plant` and `sensors` (noise seeded with `seed`), starting at rest at the centre
/// with the chambers at the closed-centre equilibrium, and returns one row per period with
/// `finger` in the `finger` column. Errors name the key of `plant` / `sensors` / `config`.
pub fn identification_record(
    plant: &PlantParams,
    sensors: &SensorParams,
    config: &FingerConfig,
    plan: &IdentPlan,
    finger: usize,
    seed: u64,
) -> Result<Vec<SampleRecord>, SimError> {
    let period_s = plant.period_s;
    let mut sim = SimFinger::new(plant, sensors, &config.calibration, seed)?;
    sim.set_rest_at_equilibrium(plan.centre_mm, 5.0)
        .map_err(|e| e.prefixed("ident"))?;
    let mut f = Finger::new(config, period_s).map_err(|e| SimError::Invalid {
        path: "finger".into(),
        reason: e.to_string(),
    })?;
    let cal = f.calibration().clone();
    let mut rows = Vec::new();
    let mut raw = sim.tick(f.safe_output_code());
    let mut k: u64 = 0;
    for phase in plan.phases() {
        let (open_v, duration_s) = match phase {
            Phase::Closed {
                reference,
                duration_s,
            } => {
                if matches!(f.state(), FingerState::Fault(_)) {
                    f.reset();
                }
                f.set_reference(reference);
                (None, duration_s)
            }
            Phase::Open {
                valve_v,
                duration_s,
            } => {
                if f.state() != FingerState::Idle {
                    f.reset();
                }
                (Some(valve_v), duration_s)
            }
        };
        let ticks = (duration_s / period_s).round() as u64;
        for _ in 0..ticks {
            let t_s = k as f64 * period_s;
            let out = f.step(Some(&raw.fresh()));
            let mut row = SampleRecord::from_output(k, t_s, finger, &out);
            let code = match open_v {
                Some(v) => {
                    let code = cal.dac_from_volts(v);
                    row.valve_v = cal.volts_from_dac(code);
                    row.u_v = row.valve_v - tpg_control::finger::VALVE_CENTRE_V;
                    code
                }
                None => out.valve_code,
            };
            rows.push(row);
            raw = sim.tick(code);
            k += 1;
        }
    }
    Ok(rows)
}
