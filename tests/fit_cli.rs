//! The `tpg-sim fit` command: a short identification record from the lab fitted end to end
//! (plant.toml that loads, the plot), and the errors a user sees for an unreadable record, a
//! finger the record does not have, several fingers without `--finger`, and a missing column.

use std::path::Path;
use std::process::{Command, Output};

use tpgd::control::record::SampleRecord;
use tpgd::finger::FingerConfig;
use tpgd::sim::fit::ident::{identification_record, IdentPlan};
use tpgd::sim::{FittedPlant, PlantParams, SensorParams};

fn tpg_sim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tpg-sim"))
}

/// A ~9 s identification record of a plant with a 500 kPa supply.
fn short_record(finger: usize) -> Vec<SampleRecord> {
    let plan = IdentPlan {
        step_amplitudes_mm: vec![6.0],
        pulse_v: vec![1.0],
        drift_s: 0.5,
        chirp_hz: vec![1.0],
        ..IdentPlan::default()
    };
    let mut plant = PlantParams::default();
    plant.gas.supply_gauge_kpa = 500.0;
    identification_record(
        &plant,
        &SensorParams::default(),
        &FingerConfig::default(),
        &plan,
        finger,
        3,
    )
    .unwrap()
}

fn write(path: &Path, rows: &[SampleRecord]) {
    let f = std::fs::File::create(path).unwrap();
    tpgd::sim::record::write_csv(f, rows).unwrap();
}

fn run(args: &[&std::ffi::OsStr]) -> (Output, String) {
    let out = tpg_sim().arg("fit").args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    (out, stderr)
}

#[test]
fn fit_writes_a_plant_that_loads_and_a_plot() {
    let dir = tempfile::tempdir().unwrap();
    let record = dir.path().join("ident.csv");
    write(&record, &short_record(1));
    let out_toml = dir.path().join("plant.toml");
    let (out, stderr) = run(&[
        "--record".as_ref(),
        record.as_os_str(),
        "--out".as_ref(),
        out_toml.as_os_str(),
        // A small budget: this checks the command, not the fit (crates/tpg-sim/tests/fit.rs).
        "--starts".as_ref(),
        "1".as_ref(),
        "--iterations".as_ref(),
        "20".as_ref(),
        "--polish-iterations".as_ref(),
        "2".as_ref(),
        "--search-windows".as_ref(),
        "6".as_ref(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("replay RMS") && stdout.contains("gas.supply_gauge_kpa"),
        "{stdout}"
    );
    let fitted = FittedPlant::load(&out_toml).unwrap();
    assert_eq!(fitted.fit.finger, 1, "the record's only finger");
    assert!(fitted.fit.rms_position_mm.is_finite());
    assert_eq!(fitted.parameters.len(), tpgd::sim::FitKey::ALL.len());
    let png = std::fs::read(dir.path().join("plant.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG"), "a PNG next to plant.toml");
}

#[test]
fn errors_name_the_file_the_finger_and_the_column() {
    let dir = tempfile::tempdir().unwrap();
    let out_toml = dir.path().join("plant.toml");
    // Unreadable record.
    let missing = dir.path().join("nope.csv");
    let (out, e) = run(&[
        "--record".as_ref(),
        missing.as_os_str(),
        "--out".as_ref(),
        out_toml.as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(e.contains("nope.csv") && e.contains("No such file"), "{e}");
    // A finger the record does not have.
    let rows = short_record(0);
    let record = dir.path().join("ident.csv");
    write(&record, &rows[..2000]);
    let (out, e) = run(&[
        "--record".as_ref(),
        record.as_os_str(),
        "--out".as_ref(),
        out_toml.as_os_str(),
        "--finger".as_ref(),
        "2".as_ref(),
    ]);
    assert!(!out.status.success());
    assert!(
        e.contains("--finger 2") && e.contains("no rows of finger 2") && e.contains("it has: 0"),
        "{e}"
    );
    // Two fingers and no --finger.
    let mut two = rows[..2000].to_vec();
    two.extend(
        rows[..2000]
            .iter()
            .map(|r| SampleRecord { finger: 1.0, ..*r }),
    );
    write(&record, &two);
    let (out, e) = run(&[
        "--record".as_ref(),
        record.as_os_str(),
        "--out".as_ref(),
        out_toml.as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(e.contains("fingers 0, 1") && e.contains("--finger"), "{e}");
    // No pressure column.
    let text = "t_s,finger,valve_v,position_mm\n".to_string()
        + &(0..500)
            .map(|k| format!("{},0,5,30\n", k as f64 * 1e-3))
            .collect::<String>();
    std::fs::write(&record, text).unwrap();
    let (out, e) = run(&[
        "--record".as_ref(),
        record.as_os_str(),
        "--out".as_ref(),
        out_toml.as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(
        e.contains("finger 0") && e.contains("\"pa_kpa\" is missing"),
        "{e}"
    );
    // A cell that is not a number: the reader names line and column.
    std::fs::write(&record, "t_s,finger,valve_v\n0,0,x\n").unwrap();
    let (out, e) = run(&[
        "--record".as_ref(),
        record.as_os_str(),
        "--out".as_ref(),
        out_toml.as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(e.contains("line 2") && e.contains("\"valve_v\""), "{e}");
    assert!(!out_toml.exists(), "nothing written on an error");
}
