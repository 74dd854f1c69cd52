//! Pure conversions between what the MCU puts on the wire and physical units.
//!
//! One implementation is shared by the simulated sensors (`sim::sensors`, physics → codes) and by
//! the host side (the finger's calibration, codes → mm and kPa), so the two can only disagree
//! where a test or a user makes them disagree on purpose (different `CalibrationParams`).
//!
//! The chain for position is stroke (mm) ↔ joint angle (°) through a [`Linkage`](crate::calibration::Linkage) map, then joint
//! angle ↔ encoder counts (500 ppr quadrature = 2000 counts/rev, seed Table 1, docs/physics.md
//! "Hardware"). Pressures: 12-bit ADC code ↔ volts ↔ kPa gauge (Festo SPTW-P10R: 0–10 V ↔
//! 0–10 bar relative). Valve: volts ↔ 12-bit DAC code (MPYE-5 setpoint 0–10 V, closed centre 5 V).
//!
//! Converters use the usual ideal converter transfer `V = V_fs · code / 2^bits`, so with 12 bits
//! and 10 V the code 2048 is exactly 5 V, the MPYE's closed centre. Everything here is pure,
//! deterministic and allocation-free after construction (a table linkage allocates once).
//!
//! Codes are the wire's types ([`DacCode`], [`AdcCode`]) from end to end, and a converter's width
//! must be the wire's ([`CODE_BITS`], 12): a wider DAC would produce codes the wire cannot carry,
//! a narrower one codes the MCU would read at the wrong scale, so both are refused at validation
//! (the full-scale voltage stays configurable: it is the converter's reference, not the wire's).

use serde::{Deserialize, Serialize};
use tpg_protocol::{AdcCode, DacCode, CODE_BITS};

/// A calibration parameter that is out of range, with the key path and the allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// A numeric key outside its allowed range (or not finite).
    #[error("calibration.{path} = {value}: expected {allowed}")]
    OutOfRange {
        /// Key path below `calibration`, e.g. `linkage.deg_per_mm`.
        path: String,
        /// The offending value.
        value: f64,
        /// Human-readable allowed range.
        allowed: &'static str,
    },
    /// A structural problem (table lengths, monotonicity), with the key path.
    #[error("calibration.{path}: {reason}")]
    Invalid {
        /// Key path below `calibration`.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

fn check(path: &str, value: f64, ok: bool, allowed: &'static str) -> Result<(), CalibrationError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(CalibrationError::OutOfRange {
            path: path.to_string(),
            value,
            allowed,
        })
    }
}

/// Joint angle ↔ rod stroke map of the finger linkage (geometry, docs/physics.md "Hardware":
/// "configure it (linear or table)" \[A\]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LinkageParams {
    /// `angle_deg = angle_at_zero_deg + deg_per_mm · stroke_mm`.
    Linear {
        /// Joint angle at stroke 0 (rod fully retracted), degrees \[A\].
        angle_at_zero_deg: f64,
        /// Joint rotation per millimetre of stroke, °/mm; negative if the joint turns the other
        /// way. Default 1.2 °/mm = 90° over the 75 mm stroke \[A\], i.e. 0.15 mm per count.
        deg_per_mm: f64,
    },
    /// Piecewise-linear table, extrapolated linearly beyond its ends (the piston can sit a
    /// fraction of a millimetre inside an end stop).
    Table {
        /// Stroke points, mm, strictly increasing, at least two.
        stroke_mm: Vec<f64>,
        /// Joint angle at each stroke point, degrees, strictly monotonic (either direction) so
        /// that the map can be inverted.
        angle_deg: Vec<f64>,
    },
}

impl Default for LinkageParams {
    fn default() -> Self {
        LinkageParams::Linear {
            angle_at_zero_deg: 0.0,
            deg_per_mm: 1.2,
        }
    }
}

/// Quadrature encoder on the finger joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderParams {
    /// Counts per joint revolution: 500 ppr × 4 quadrature edges = 2000 (seed Table 1).
    pub counts_per_rev: u32,
    /// Count reported at joint angle 0° (homing offset).
    pub zero_count: i32,
    /// Counts decrease when the joint angle increases (encoder mounted the other way round).
    pub invert: bool,
}

impl Default for EncoderParams {
    fn default() -> Self {
        EncoderParams {
            counts_per_rev: 2000,
            zero_count: 0,
            invert: false,
        }
    }
}

/// An ideal N-bit converter spanning `0..full_scale_v` volts: `V = full_scale_v · code / 2^bits`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConverterParams {
    /// Resolution in bits. Must be 12, the width of the codes the wire carries (docs/protocol.md
    /// "Payloads"); the key stays so that a calibration written for other hardware is refused
    /// with its name instead of being mis-scaled. Default 12.
    pub bits: u8,
    /// Full-scale voltage, V. Default 10 V (SPTW-P10R output, MPYE-5 setpoint range).
    pub full_scale_v: f64,
}

impl Default for ConverterParams {
    fn default() -> Self {
        ConverterParams {
            bits: CODE_BITS,
            full_scale_v: 10.0,
        }
    }
}

/// One pressure transducer: `kPa_gauge = (V − zero_v) · kpa_per_v`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PressureSensorParams {
    /// Sensitivity, kPa per volt. SPTW-P10R: 0–10 bar relative over 0–10 V = 100 kPa/V.
    pub kpa_per_v: f64,
    /// Output voltage at 0 kPa gauge, V (zero offset found at calibration). Default 0.
    pub zero_v: f64,
}

impl Default for PressureSensorParams {
    fn default() -> Self {
        PressureSensorParams {
            kpa_per_v: 100.0,
            zero_v: 0.0,
        }
    }
}

/// Everything needed to turn one finger's raw feedback into mm and kPa and volts into DAC codes.
/// The default is each part's default (linear 1.2 °/mm linkage, 2000 counts/rev, 12-bit 0–10 V
/// converters, 100 kPa/V sensors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationParams {
    /// Stroke ↔ joint angle.
    pub linkage: LinkageParams,
    /// Joint angle ↔ counts.
    pub encoder: EncoderParams,
    /// Pressure ADC (both channels).
    pub adc: ConverterParams,
    /// Sensor on chamber A (cap side, chamber 1 of docs/physics.md).
    pub pressure_a: PressureSensorParams,
    /// Sensor on chamber B (rod side, chamber 2).
    pub pressure_b: PressureSensorParams,
    /// Valve setpoint DAC.
    pub dac: ConverterParams,
}

impl CalibrationParams {
    /// Checks every key; the error names the key path below `calibration`.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        match &self.linkage {
            LinkageParams::Linear {
                angle_at_zero_deg,
                deg_per_mm,
            } => {
                check(
                    "linkage.angle_at_zero_deg",
                    *angle_at_zero_deg,
                    angle_at_zero_deg.abs() <= 3600.0,
                    "a finite angle within ±3600°",
                )?;
                check(
                    "linkage.deg_per_mm",
                    *deg_per_mm,
                    deg_per_mm.abs() >= 1e-3 && deg_per_mm.abs() <= 100.0,
                    "0.001 ≤ |deg_per_mm| ≤ 100",
                )?;
            }
            LinkageParams::Table {
                stroke_mm,
                angle_deg,
            } => validate_table(stroke_mm, angle_deg)?,
        }
        let e = &self.encoder;
        if !(1..=1_000_000).contains(&e.counts_per_rev) {
            return Err(CalibrationError::OutOfRange {
                path: "encoder.counts_per_rev".into(),
                value: f64::from(e.counts_per_rev),
                allowed: "1..=1000000",
            });
        }
        validate_converter("adc", &self.adc)?;
        validate_converter("dac", &self.dac)?;
        for (name, p) in [
            ("pressure_a", &self.pressure_a),
            ("pressure_b", &self.pressure_b),
        ] {
            check(
                &format!("{name}.kpa_per_v"),
                p.kpa_per_v,
                p.kpa_per_v.abs() >= 1e-3 && p.kpa_per_v.abs() <= 1e5,
                "0.001 ≤ |kpa_per_v| ≤ 100000",
            )?;
            check(
                &format!("{name}.zero_v"),
                p.zero_v,
                p.zero_v.abs() <= 100.0,
                "|zero_v| ≤ 100 V",
            )?;
        }
        Ok(())
    }
}

fn validate_converter(name: &str, c: &ConverterParams) -> Result<(), CalibrationError> {
    if c.bits != CODE_BITS {
        return Err(CalibrationError::OutOfRange {
            path: format!("{name}.bits"),
            value: f64::from(c.bits),
            allowed: "12: the wire carries 12-bit codes",
        });
    }
    check(
        &format!("{name}.full_scale_v"),
        c.full_scale_v,
        c.full_scale_v > 0.0 && c.full_scale_v <= 100.0,
        "0 < full_scale_v ≤ 100 V",
    )
}

fn validate_table(stroke_mm: &[f64], angle_deg: &[f64]) -> Result<(), CalibrationError> {
    let invalid = |path: &str, reason: String| CalibrationError::Invalid {
        path: path.to_string(),
        reason,
    };
    if stroke_mm.len() != angle_deg.len() {
        return Err(invalid(
            "linkage",
            format!(
                "stroke_mm has {} points but angle_deg has {}",
                stroke_mm.len(),
                angle_deg.len()
            ),
        ));
    }
    if stroke_mm.len() < 2 {
        return Err(invalid(
            "linkage.stroke_mm",
            format!("needs at least 2 points, has {}", stroke_mm.len()),
        ));
    }
    for (i, (&x, &a)) in stroke_mm.iter().zip(angle_deg).enumerate() {
        check(
            &format!("linkage.stroke_mm[{i}]"),
            x,
            true,
            "a finite value",
        )?;
        check(
            &format!("linkage.angle_deg[{i}]"),
            a,
            true,
            "a finite value",
        )?;
    }
    for i in 1..stroke_mm.len() {
        if stroke_mm[i] <= stroke_mm[i - 1] {
            return Err(invalid(
                &format!("linkage.stroke_mm[{i}]"),
                format!(
                    "{} must be greater than the previous point {}",
                    stroke_mm[i],
                    stroke_mm[i - 1]
                ),
            ));
        }
    }
    let increasing = angle_deg[1] > angle_deg[0];
    for i in 1..angle_deg.len() {
        let ok = if increasing {
            angle_deg[i] > angle_deg[i - 1]
        } else {
            angle_deg[i] < angle_deg[i - 1]
        };
        if !ok {
            return Err(invalid(
                &format!("linkage.angle_deg[{i}]"),
                "must be strictly monotonic so the linkage can be inverted".to_string(),
            ));
        }
    }
    Ok(())
}

/// A validated stroke ↔ joint-angle map.
#[derive(Debug, Clone, PartialEq)]
pub enum Linkage {
    /// `angle = a0 + k · x`.
    Linear {
        /// Angle at stroke 0, degrees.
        a0_deg: f64,
        /// Degrees per millimetre (non-zero).
        k_deg_per_mm: f64,
    },
    /// Piecewise-linear, strictly increasing stroke, strictly monotonic angle.
    Table {
        /// Stroke points, mm.
        x_mm: Vec<f64>,
        /// Angles, degrees.
        a_deg: Vec<f64>,
    },
}

/// Index `i` of the segment `[t[i], t[i+1]]` to use for `v` in the increasing sequence `t`
/// (the first or last segment outside the table: linear extrapolation).
fn segment(t: &[f64], v: f64) -> usize {
    let n = t.len();
    // Number of interior knots ≤ v; the table is short (tens of points), a binary search is cheap.
    let p = t[1..n - 1].partition_point(|&k| k <= v);
    p.min(n - 2)
}

fn lerp(x0: f64, x1: f64, y0: f64, y1: f64, x: f64) -> f64 {
    y0 + (y1 - y0) * (x - x0) / (x1 - x0)
}

impl Linkage {
    /// Builds the map from validated parameters.
    pub fn new(params: &LinkageParams) -> Result<Self, CalibrationError> {
        match params {
            LinkageParams::Linear {
                angle_at_zero_deg,
                deg_per_mm,
            } => {
                check(
                    "linkage.deg_per_mm",
                    *deg_per_mm,
                    deg_per_mm.abs() >= 1e-3 && deg_per_mm.abs() <= 100.0,
                    "0.001 ≤ |deg_per_mm| ≤ 100",
                )?;
                check(
                    "linkage.angle_at_zero_deg",
                    *angle_at_zero_deg,
                    angle_at_zero_deg.abs() <= 3600.0,
                    "a finite angle within ±3600°",
                )?;
                Ok(Linkage::Linear {
                    a0_deg: *angle_at_zero_deg,
                    k_deg_per_mm: *deg_per_mm,
                })
            }
            LinkageParams::Table {
                stroke_mm,
                angle_deg,
            } => {
                validate_table(stroke_mm, angle_deg)?;
                Ok(Linkage::Table {
                    x_mm: stroke_mm.clone(),
                    a_deg: angle_deg.clone(),
                })
            }
        }
    }

    /// Joint angle (degrees) for a rod stroke (mm).
    pub fn angle_deg(&self, stroke_mm: f64) -> f64 {
        match self {
            Linkage::Linear {
                a0_deg,
                k_deg_per_mm,
            } => a0_deg + k_deg_per_mm * stroke_mm,
            Linkage::Table { x_mm, a_deg } => {
                let i = segment(x_mm, stroke_mm);
                lerp(x_mm[i], x_mm[i + 1], a_deg[i], a_deg[i + 1], stroke_mm)
            }
        }
    }

    /// Rod stroke (mm) for a joint angle (degrees): the exact inverse of [`Linkage::angle_deg`].
    pub fn stroke_mm(&self, angle_deg: f64) -> f64 {
        match self {
            Linkage::Linear {
                a0_deg,
                k_deg_per_mm,
            } => (angle_deg - a0_deg) / k_deg_per_mm,
            Linkage::Table { x_mm, a_deg } => {
                let n = a_deg.len();
                // Search in increasing order whichever way the angle runs.
                let i = if a_deg[1] > a_deg[0] {
                    segment(a_deg, angle_deg)
                } else {
                    let p = a_deg[1..n - 1].partition_point(|&k| k >= angle_deg);
                    p.min(n - 2)
                };
                lerp(a_deg[i], a_deg[i + 1], x_mm[i], x_mm[i + 1], angle_deg)
            }
        }
    }
}

/// An ideal converter of the wire's width: `V = full_scale_v · code / 2^12`, codes `0..=4095`.
/// Raw codes stay inside this module; callers see [`DacCode`] and [`AdcCode`].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Converter {
    volts_per_code: f64,
}

/// Highest code of a [`CODE_BITS`]-wide converter (4095).
const MAX_CODE: u16 = ((1u32 << CODE_BITS) - 1) as u16;

impl Converter {
    /// Builds a converter from validated parameters; `name` is the key for errors (`adc`, `dac`).
    fn new(name: &str, p: &ConverterParams) -> Result<Self, CalibrationError> {
        validate_converter(name, p)?;
        Ok(Converter {
            volts_per_code: p.full_scale_v / f64::from(1u32 << CODE_BITS),
        })
    }

    /// Volts for a raw code of the wire's width.
    fn volts(&self, code: u16) -> f64 {
        f64::from(code.min(MAX_CODE)) * self.volts_per_code
    }

    /// Nearest code for a voltage, saturated to `0..=4095`. A non-finite voltage gives the
    /// mid-scale code (5 V on a 10 V converter: the MPYE-5's closed centre, its safe setpoint).
    fn code(&self, volts: f64) -> u16 {
        if !volts.is_finite() {
            return MAX_CODE / 2 + 1;
        }
        let c = (volts / self.volts_per_code).round();
        c.clamp(0.0, f64::from(MAX_CODE)) as u16
    }
}

/// One pressure channel: ADC code ↔ kPa gauge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PressureChannel {
    adc: Converter,
    kpa_per_v: f64,
    zero_v: f64,
}

impl PressureChannel {
    /// Pressure (kPa gauge) that the sensor reports as `code`.
    pub fn kpa(&self, code: AdcCode) -> f64 {
        (self.adc.volts(code.get()) - self.zero_v) * self.kpa_per_v
    }

    /// Sensor output voltage for a pressure (kPa gauge), before the ADC (not saturated).
    pub fn volts(&self, kpa_gauge: f64) -> f64 {
        kpa_gauge / self.kpa_per_v + self.zero_v
    }

    /// ADC code for a pressure (kPa gauge); saturates like a real sensor/ADC pair at 0 and at
    /// full scale (SPTW-P10R cannot report vacuum).
    pub fn code(&self, kpa_gauge: f64) -> AdcCode {
        AdcCode::saturating(self.adc.code(self.volts(kpa_gauge)))
    }
}

/// A validated calibration of one finger.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    linkage: Linkage,
    counts_per_deg: f64,
    zero_count: i32,
    count_sign: f64,
    pressure_a: PressureChannel,
    pressure_b: PressureChannel,
    dac: Converter,
}

impl Calibration {
    /// Validates `params` and builds the converters (allocates only for a table linkage).
    pub fn new(params: &CalibrationParams) -> Result<Self, CalibrationError> {
        params.validate()?;
        let adc = Converter::new("adc", &params.adc)?;
        let channel = |p: &PressureSensorParams| PressureChannel {
            adc,
            kpa_per_v: p.kpa_per_v,
            zero_v: p.zero_v,
        };
        Ok(Calibration {
            linkage: Linkage::new(&params.linkage)?,
            counts_per_deg: f64::from(params.encoder.counts_per_rev) / 360.0,
            zero_count: params.encoder.zero_count,
            count_sign: if params.encoder.invert { -1.0 } else { 1.0 },
            pressure_a: channel(&params.pressure_a),
            pressure_b: channel(&params.pressure_b),
            dac: Converter::new("dac", &params.dac)?,
        })
    }

    /// The stroke ↔ angle map.
    pub fn linkage(&self) -> &Linkage {
        &self.linkage
    }

    /// Encoder count for a joint angle: the nearest count (quantisation error ≤ half a count,
    /// unbiased), saturated to the `i32` range.
    pub fn counts_from_deg(&self, angle_deg: f64) -> i32 {
        let c = (self.count_sign * angle_deg * self.counts_per_deg).round()
            + f64::from(self.zero_count);
        if c.is_nan() {
            return self.zero_count;
        }
        c.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    }

    /// Joint angle (degrees) at the centre of an encoder count.
    pub fn deg_from_counts(&self, count: i32) -> f64 {
        (f64::from(count) - f64::from(self.zero_count)) * self.count_sign / self.counts_per_deg
    }

    /// Encoder count for a rod stroke (mm), through the linkage.
    pub fn counts_from_mm(&self, stroke_mm: f64) -> i32 {
        self.counts_from_deg(self.linkage.angle_deg(stroke_mm))
    }

    /// Rod stroke (mm) for an encoder count, through the linkage.
    pub fn mm_from_counts(&self, count: i32) -> f64 {
        self.linkage.stroke_mm(self.deg_from_counts(count))
    }

    /// Stroke covered by one count at a given stroke, mm (the local position resolution).
    pub fn mm_per_count_at(&self, stroke_mm: f64) -> f64 {
        let c = self.counts_from_mm(stroke_mm);
        (self.mm_from_counts(c.saturating_add(1)) - self.mm_from_counts(c)).abs()
    }

    /// The count that reads joint angle 0° (`encoder.zero_count`, or what homing set).
    pub fn zero_count(&self) -> i32 {
        self.zero_count
    }

    /// Moves the encoder zero so that `count` reads `stroke_mm` (homing: the count at the end
    /// stop reads `home_mm`). Exact in counts: the zero is `count` minus the counts `stroke_mm`
    /// lies from the zero, so `mm_from_counts(count)` is `stroke_mm` to within half a count.
    /// Returns the new zero.
    pub fn set_zero_at(&mut self, count: i32, stroke_mm: f64) -> i32 {
        let from_zero = i64::from(self.counts_from_mm(stroke_mm)) - i64::from(self.zero_count);
        let zero = (i64::from(count) - from_zero).clamp(i64::from(i32::MIN), i64::from(i32::MAX));
        self.zero_count = zero as i32;
        self.zero_count
    }

    /// Chamber A (cap side) channel.
    pub fn pressure_a(&self) -> &PressureChannel {
        &self.pressure_a
    }

    /// Chamber B (rod side) channel.
    pub fn pressure_b(&self) -> &PressureChannel {
        &self.pressure_b
    }

    /// Chamber A pressure, kPa gauge, from its ADC code.
    pub fn pa_kpa(&self, code: AdcCode) -> f64 {
        self.pressure_a.kpa(code)
    }

    /// Chamber B pressure, kPa gauge, from its ADC code.
    pub fn pb_kpa(&self, code: AdcCode) -> f64 {
        self.pressure_b.kpa(code)
    }

    /// Valve setpoint volts for a DAC code, on this calibration's full scale.
    pub fn volts_from_dac(&self, code: DacCode) -> f64 {
        self.dac.volts(code.get())
    }

    /// DAC code for a valve setpoint in volts (nearest, saturated; non-finite → closed centre),
    /// on this calibration's full scale: the code that goes on the wire.
    pub fn dac_from_volts(&self, volts: f64) -> DacCode {
        // `Converter::code` is already within 0..=4095; `saturating` only states it in the type.
        DacCode::saturating(self.dac.code(volts))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_validates_and_centre_code_is_exactly_5_v() {
        let cal = Calibration::new(&CalibrationParams::default()).unwrap();
        assert_eq!(cal.dac_from_volts(5.0), DacCode::CENTRE);
        assert_eq!(cal.volts_from_dac(DacCode::CENTRE), 5.0);
        assert_eq!(cal.dac_from_volts(f64::NAN), DacCode::CENTRE);
        assert_eq!(cal.dac_from_volts(-3.0), DacCode::MIN);
        assert_eq!(cal.dac_from_volts(11.0), DacCode::MAX);
    }

    #[test]
    fn the_default_dac_is_the_wires_nominal_mapping() {
        // The default calibration and the protocol's documented 10 V / 4096 mapping give the
        // same code for every setpoint, so the MCU applies the volts the finger computed.
        let cal = Calibration::new(&CalibrationParams::default()).unwrap();
        for i in 0..=20_000 {
            let v = -0.5 + 11.0 * f64::from(i) / 20_000.0;
            assert_eq!(
                cal.dac_from_volts(v),
                DacCode::from_volts_saturating(v),
                "{v} V"
            );
        }
        for c in 0..=4095 {
            let code = DacCode::new(c).unwrap();
            assert_eq!(cal.volts_from_dac(code), code.volts());
        }
    }

    #[test]
    fn a_converter_width_other_than_the_wires_is_refused_with_its_key() {
        for bits in [1u8, 8, 11, 13, 16] {
            for (name, set) in [
                (
                    "dac",
                    (|p: &mut CalibrationParams, b| p.dac.bits = b) as fn(&mut _, u8),
                ),
                ("adc", |p: &mut CalibrationParams, b| p.adc.bits = b),
            ] {
                let mut p = CalibrationParams::default();
                set(&mut p, bits);
                let e = Calibration::new(&p).unwrap_err().to_string();
                assert_eq!(
                    e,
                    format!(
                        "calibration.{name}.bits = {bits}: expected 12: the wire carries 12-bit \
                         codes"
                    )
                );
            }
        }
    }

    #[test]
    fn a_non_default_full_scale_scales_the_codes() {
        // A 10.24 V reference: 4 V is 1600 codes, not the nominal 1638.
        let mut p = CalibrationParams::default();
        p.dac.full_scale_v = 10.24;
        let cal = Calibration::new(&p).unwrap();
        assert_eq!(cal.dac_from_volts(4.0).get(), 1600);
        assert_eq!(DacCode::from_volts_saturating(4.0).get(), 1638);
        assert!((cal.volts_from_dac(cal.dac_from_volts(4.0)) - 4.0).abs() < 1e-12);
    }

    #[test]
    fn default_resolution_is_0_15_mm_per_count() {
        let cal = Calibration::new(&CalibrationParams::default()).unwrap();
        // 2000 counts/rev = 0.18°/count; 1.2°/mm → 0.15 mm/count.
        assert!((cal.mm_per_count_at(30.0) - 0.15).abs() < 1e-12);
        assert_eq!(cal.counts_from_mm(75.0), 500);
    }

    #[test]
    fn set_zero_at_makes_the_count_read_the_stroke() {
        let mut cal = Calibration::new(&CalibrationParams {
            encoder: EncoderParams {
                zero_count: 12_345,
                invert: true,
                ..Default::default()
            },
            ..Default::default()
        })
        .unwrap();
        for (count, mm) in [(-20_000, 0.0), (7, 3.3), (31_000, -1.0)] {
            cal.set_zero_at(count, mm);
            assert!(
                (cal.mm_from_counts(count) - mm).abs() <= 0.075 + 1e-12,
                "{count} {mm}"
            );
        }
        assert_eq!(cal.set_zero_at(500, 0.0), 500);
        assert_eq!(cal.zero_count(), 500);
    }

    #[test]
    fn rejects_bad_table_with_key_path() {
        let p = CalibrationParams {
            linkage: LinkageParams::Table {
                stroke_mm: vec![0.0, 10.0, 5.0],
                angle_deg: vec![0.0, 10.0, 20.0],
            },
            ..Default::default()
        };
        let e = p.validate().unwrap_err();
        assert!(e.to_string().contains("linkage.stroke_mm[2]"), "{e}");
        let p = CalibrationParams {
            linkage: LinkageParams::Table {
                stroke_mm: vec![0.0, 10.0, 20.0],
                angle_deg: vec![0.0, 10.0, 10.0],
            },
            ..Default::default()
        };
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("linkage.angle_deg[2]"));
    }

    #[test]
    fn rejects_out_of_range_scalars() {
        let mut p = CalibrationParams::default();
        p.adc.bits = 20;
        assert!(p.validate().unwrap_err().to_string().contains("adc.bits"));
        let mut p = CalibrationParams::default();
        p.pressure_b.kpa_per_v = f64::NAN;
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("pressure_b.kpa_per_v"));
        let p = CalibrationParams {
            linkage: LinkageParams::Linear {
                angle_at_zero_deg: 0.0,
                deg_per_mm: 0.0,
            },
            ..Default::default()
        };
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("linkage.deg_per_mm"));
    }

    #[test]
    fn decreasing_table_inverts() {
        let l = Linkage::new(&LinkageParams::Table {
            stroke_mm: vec![0.0, 25.0, 50.0, 75.0],
            angle_deg: vec![90.0, 65.0, 35.0, 0.0],
        })
        .unwrap();
        for x in [-1.0, 0.0, 12.5, 25.0, 40.0, 75.0, 76.0] {
            assert!((l.stroke_mm(l.angle_deg(x)) - x).abs() < 1e-12, "x = {x}");
        }
        assert!((l.angle_deg(40.0) - 47.0).abs() < 1e-12);
    }

    #[test]
    fn serde_round_trip_and_unknown_keys_rejected() {
        let p = CalibrationParams {
            linkage: LinkageParams::Table {
                stroke_mm: vec![0.0, 75.0],
                angle_deg: vec![0.0, 80.0],
            },
            ..Default::default()
        };
        let s = toml::to_string(&p).unwrap();
        let back: CalibrationParams = toml::from_str(&s).unwrap();
        assert_eq!(back, p);
        let bad = "[encoder]\ncounts_per_rev = 2000\ncounts = 3\n";
        assert!(toml::from_str::<CalibrationParams>(bad).is_err());
        let bad =
            "[linkage]\nkind = \"linear\"\nangle_at_zero_deg = 0.0\ndeg_per_mm = 1.0\nx = 1\n";
        assert!(toml::from_str::<CalibrationParams>(bad).is_err());
    }
}
