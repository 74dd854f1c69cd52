//! `tpg-sim tune --plant`'s config fragment as the daemon sees it: it merges into
//! config/tpgd.toml (comments kept), loads and validates as the daemon's config, and changes only
//! the tuned finger's controller keys; a bad fragment is refused naming the key; and the CLI
//! names what is wrong (missing plant file, bad finger, missing --out, gains that fail
//! validation) without writing a fragment.

use std::path::{Path, PathBuf};
use std::process::Command;

use tpgd::config::fragment::{self, FragmentError};
use tpgd::config::{Config, DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN};
use tpgd::control::ControllerParams;
use tpgd::sim::lab::plant_tune::{changed_keys, fragment_toml};

/// Dotted key → value of every leaf (arrays of tables by index: `finger[1].controller.kind`).
fn leaves(prefix: &str, v: &toml::Value, out: &mut Vec<(String, toml::Value)>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(&p, v, out);
            }
        }
        toml::Value::Array(a) if a.iter().all(|x| x.is_table()) && !a.is_empty() => {
            for (i, x) in a.iter().enumerate() {
                leaves(&format!("{prefix}[{i}]"), x, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

fn flat(text: &str) -> Vec<(String, toml::Value)> {
    let mut out = Vec::new();
    leaves("", &toml::Value::Table(text.parse().unwrap()), &mut out);
    out
}

fn proposed() -> (ControllerParams, ControllerParams) {
    let config = Config::embedded().unwrap();
    let current = config.finger[1].controller.clone();
    let mut proposed = current.clone();
    proposed.fopid.kp = 0.25;
    proposed.fopid.ki = 5.5;
    proposed.ac_ppf.t0_s = 0.3;
    (current, proposed)
}

#[test]
fn the_fragment_merges_into_the_default_config_and_changes_only_that_fingers_controller_keys() {
    let (current, proposed) = proposed();
    let changes = changed_keys(&current, &proposed).unwrap();
    let keys: Vec<&str> = changes.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(keys, ["ac_ppf.t0_s", "fopid.ki", "fopid.kp"]);
    let text = fragment_toml(1, &changes, "Proposed by a test.\nSecond line.").unwrap();
    assert!(
        text.starts_with("# Proposed by a test.\n# Second line.\n"),
        "{text}"
    );
    let (merged, config) =
        fragment::check(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN, &text, "fragment.toml").unwrap();
    // The daemon's view: finger 1 runs the proposed controller, the others are untouched.
    let default = Config::embedded().unwrap();
    assert_eq!(config.finger[1].controller, proposed);
    assert_eq!(config.finger[0], default.finger[0]);
    assert_eq!(config.finger[2], default.finger[2]);
    assert_eq!(config.finger[1].limits, default.finger[1].limits);
    // The file's view: exactly the three keys differ, and the comments are still there.
    let before = flat(DEFAULT_CONFIG_TOML);
    let after = flat(&merged);
    assert_eq!(before.len(), after.len(), "no key added or lost");
    let differ: Vec<&str> = after
        .iter()
        .filter(|kv| !before.contains(kv))
        .map(|(k, _)| k.as_str())
        .collect();
    assert_eq!(
        differ,
        [
            "finger[1].controller.ac_ppf.t0_s",
            "finger[1].controller.fopid.ki",
            "finger[1].controller.fopid.kp",
        ]
    );
    let comment = "# Control law: \"acrppc\" (ACRPPC-FOPID, the paper's)";
    assert_eq!(
        merged.matches(comment).count(),
        DEFAULT_CONFIG_TOML.matches(comment).count()
    );
    assert_eq!(
        merged.matches("\n[[finger]]\n").count(),
        DEFAULT_CONFIG_TOML.matches("\n[[finger]]\n").count()
    );
}

#[test]
fn a_key_the_base_file_does_not_write_is_added_under_the_right_finger() {
    // A minimal file: three bare [[finger]] tables. The fragment's nested tables must land in
    // finger 1, not after the last [[finger]].
    let base = "[[finger]]\n\n[[finger]]\n\n[[finger]]\n";
    let (current, proposed) = proposed();
    let text = fragment_toml(1, &changed_keys(&current, &proposed).unwrap(), "x").unwrap();
    let (_, config) = fragment::check(base, "base.toml", &text, "fragment.toml").unwrap();
    let default = ControllerParams::default();
    assert_eq!(config.finger[1].controller.fopid.kp, 0.25);
    assert_eq!(config.finger[1].controller.ac_ppf.t0_s, 0.3);
    assert_eq!(config.finger[0].controller, default);
    assert_eq!(config.finger[2].controller, default);
}

#[test]
fn bad_fragments_are_refused_naming_the_key() {
    let out_of_range = "[[finger]]\n[[finger]]\n[finger.controller.fopid]\nkp = -1.0\n";
    let err =
        fragment::check(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN, out_of_range, "f.toml").unwrap_err();
    assert!(matches!(err, FragmentError::Config { .. }), "{err}");
    assert!(
        err.to_string().contains("finger[1].controller.fopid.kp"),
        "{err}"
    );
    let other_table = "[rt]\npriority = 10\n";
    let err = fragment::merge(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN, other_table, "f.toml")
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        "f.toml: rt: a config fragment holds only [[finger]] tables"
    );
    let four = "[[finger]]\n[[finger]]\n[[finger]]\n[[finger]]\n";
    let err = fragment::merge(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN, four, "f.toml")
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("f.toml: finger[3]: 4 [[finger]] tables"),
        "{err}"
    );
    let unknown = "[[finger]]\n[finger.controller]\nkp = 1.0\n";
    let err = fragment::check(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN, unknown, "f.toml")
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown field `kp`"), "{err}");
}

fn tpg_sim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tpg-sim"))
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fitted-plant.toml")
}

fn fails_with(cmd: &mut Command, needle: &str) {
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "succeeded: {stderr}");
    assert!(stderr.contains(needle), "{needle:?} not in: {stderr}");
}

#[test]
fn the_cli_names_a_missing_plant_file_a_bad_finger_and_a_missing_out() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fragment.toml");
    let missing = dir.path().join("nope.toml");
    fails_with(
        tpg_sim()
            .args(["tune", "--plant"])
            .arg(&missing)
            .arg("--out")
            .arg(&out),
        &format!("--plant: {}: No such file", missing.display()),
    );
    fails_with(
        tpg_sim()
            .args(["tune", "--plant"])
            .arg(fixture())
            .args(["--finger", "3", "--out"])
            .arg(&out),
        "--finger 3: expected 0..=2 (the gripper has 3 fingers)",
    );
    fails_with(
        tpg_sim().args(["tune", "--plant"]).arg(fixture()),
        "--out: tpg-sim tune --plant needs the fragment's path",
    );
    fails_with(
        tpg_sim()
            .args(["tune", "--plant"])
            .arg(fixture())
            .arg("--config")
            .arg(&missing)
            .arg("--out")
            .arg(&out),
        &format!(
            "--config: {}: cannot read the configuration",
            missing.display()
        ),
    );
    assert!(!out.exists());
}

/// The CLI end to end on the fixture with a tiny budget: a refusal writes nothing and says why;
/// a pass writes a fragment that merges into the daemon's config.
#[test]
fn the_cli_refuses_failing_gains_and_writes_a_fragment_for_passing_ones() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fragment.toml");
    let tiny = [
        "--particles",
        "2",
        "--iterations",
        "0",
        "--plants",
        "1",
        "--validation-plants",
        "3",
    ];
    // A preset whose ACRPPC bounds only hold limit-cycling gains.
    let preset = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/presets/tpgd-default.toml"),
    )
    .unwrap()
    .replace("kp = [0.001, 20.0]\nki = [0.0, 100.0]\nkd = [0.0, 2.0]\nlambda = [0.05, 1.0]\nmu = [0.01, 1.0]\nrho_inf_mm = [0.5, 4.0]\nt0_s", "kp = [15.0, 20.0]\nki = [0.0, 100.0]\nkd = [0.0, 2.0]\nlambda = [0.05, 1.0]\nmu = [0.01, 1.0]\nrho_inf_mm = [0.5, 0.6]\nt0_s");
    assert!(preset.contains("kp = [15.0, 20.0]"));
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, preset).unwrap();
    // Every searched candidate fails validation; the running (default) gains pass, so they are
    // kept: a fragment that changes no gain and says why. (Both failing is refused:
    // crates/tpg-sim/tests/plant_tune.rs.)
    let kept = tpg_sim()
        .args(["tune", "--plant"])
        .arg(fixture())
        .arg("--preset")
        .arg(&bad)
        .args(tiny)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        kept.status.success(),
        "{}",
        String::from_utf8_lossy(&kept.stderr)
    );
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.contains("the current gains are kept"), "{text}");
    assert!(!text.contains("kp ="), "a gain changed: {text}");
    std::fs::remove_file(&out).unwrap();

    let plots = dir.path().join("plots");
    let run = tpg_sim()
        .args(["tune", "--plant"])
        .arg(fixture())
        .args(tiny)
        .args(["--min-pass", "0.5", "--finger", "2", "--plots"])
        .arg(&plots)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("Validated on 3 other plants (seed 1001)"),
        "{stdout}"
    );
    assert!(stdout.contains("step-0s    proposed"), "{stdout}");
    assert!(plots.join("displacement-sine-0s.png").exists());
    let text = std::fs::read_to_string(&out).unwrap();
    let (_, config) =
        fragment::check(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN, &text, "fragment.toml").unwrap();
    let default = Config::embedded().unwrap();
    assert_eq!(config.finger[0], default.finger[0]);
    assert_eq!(config.finger[1], default.finger[1]);
}
