//! The wire and API documents against the code (issue 11 items 19–20): statements of
//! docs/protocol.md and docs/api.md that a firmware author or a script relies on, read from the
//! documents themselves, so that an edit of either side without the other fails here. The golden
//! vectors are checked by crates/tpg-protocol/tests/protocol_golden.rs; the sequences of §5
//! against the running daemon by tests/wire_conformance.rs; the reset rule by
//! tests/engine_cycle.rs (`a_sensor_fault_faults_one_finger_and_reset_clears_only_that_one`).

use std::collections::BTreeSet;

use tpgd::calibration::{Calibration, CalibrationParams};
use tpgd::config::Config;
use tpgd::control::record::COLUMNS;
use tpgd::finger::FaultReason;
use tpgd::link::LinkCounters;
use tpgd::protocol::{AdcCode, DacCode};

const PROTOCOL: &str = include_str!("../docs/protocol.md");
const API: &str = include_str!("../docs/api.md");

/// Every fault reason (the control crate's list, checked there at compile time).
fn all_fault_reasons() -> Vec<FaultReason> {
    FaultReason::ALL.to_vec()
}

/// The words between backticks in `text`.
fn backticked(text: &str) -> Vec<&str> {
    text.split('`').skip(1).step_by(2).collect()
}

/// The text from the line starting with `heading` to the next heading of the same or a higher
/// level.
fn section<'a>(doc: &'a str, heading: &str) -> &'a str {
    let start = doc
        .find(&format!("\n{heading}"))
        .unwrap_or_else(|| panic!("no heading {heading:?}"))
        + 1;
    let level = heading.chars().take_while(|&c| c == '#').count();
    let rest = &doc[start + heading.len()..];
    let end = rest
        .match_indices("\n#")
        .find(|(i, _)| {
            let h = &rest[i + 1..];
            let l = h.chars().take_while(|&c| c == '#').count();
            l <= level && h[l..].starts_with(' ')
        })
        .map_or(rest.len(), |(i, _)| i);
    &doc[start..start + heading.len() + end]
}

/// The bullet of `doc` (a line starting with "- " and its indented continuation) that starts
/// with `start`.
fn bullet<'a>(doc: &'a str, start: &str) -> &'a str {
    let at = doc
        .find(&format!("\n- {start}"))
        .unwrap_or_else(|| panic!("no bullet starting {start:?}"))
        + 1;
    let rest = &doc[at..];
    let end = rest[1..]
        .find("\n- ")
        .map_or(rest.len(), |i| i + 1)
        .min(rest.find("\n\n").unwrap_or(rest.len()));
    &rest[..end]
}

/// Every "`key` ... default N" in `doc` (N a decimal or `0x` number, optionally in backticks,
/// within 40 characters of the key), as (key, N).
fn documented_defaults(doc: &str) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    let parts: Vec<&str> = doc.split('`').collect();
    for (k, key) in parts.iter().enumerate().skip(1).step_by(2) {
        if !key.chars().all(|c| c.is_ascii_lowercase() || c == '_') || key.is_empty() {
            continue;
        }
        // What follows the key, backticks removed, up to 60 characters.
        let after: String = parts[k + 1..]
            .concat()
            .chars()
            .take(60)
            .collect::<String>()
            .replace('`', "");
        let Some(d) = after.find("default ") else {
            continue;
        };
        if d > 40 {
            continue;
        }
        let num: String = after[d + 8..]
            .chars()
            .take_while(|c| c.is_ascii_hexdigit() || *c == 'x' || *c == '.')
            .collect();
        let num = num.trim_end_matches('.');
        let v = if let Some(h) = num.strip_prefix("0x") {
            u64::from_str_radix(h, 16).ok().map(|v| v as f64)
        } else {
            num.parse::<f64>().ok()
        };
        if let Some(v) = v {
            out.push((key.to_string(), v));
        }
    }
    out
}

#[test]
fn the_defaults_protocol_md_states_are_the_configs() {
    // What a file with nothing but the three required tables gets: every built-in default.
    let built_in = Config::parse("[[finger]]\n[[finger]]\n[[finger]]\n", "built-in").unwrap();
    let shipped = Config::embedded().unwrap();
    let link_silence = |c: &Config| -> f64 {
        let v = toml::Value::try_from(&c.link).unwrap();
        v.get("silence_timeout_ms")
            .and_then(toml::Value::as_integer)
            .map_or(f64::from(tpgd::link::DEFAULT_SILENCE_TIMEOUT_MS), |v| {
                v as f64
            })
    };
    // The host-side keys §5 talks about, in both the built-in default and the shipped file.
    let code = |key: &str, c: &Config| -> Option<f64> {
        let f = &c.finger[0];
        Some(match key {
            "link_up_timeout_ms" => f64::from(c.engine.link_up_timeout_ms),
            "shutdown_cycles" => f64::from(c.engine.shutdown_cycles),
            "mcu_fault_mask" => f64::from(c.engine.mcu_fault_mask),
            "feedback_timeout_ms" => f.limits.feedback_timeout_ms,
            "status_fault_mask" => f64::from(f.status_fault_mask),
            "safe_output_v" => f.safe_output_v,
            "silence_timeout_ms" => link_silence(c),
            _ => return None,
        })
    };
    let found = documented_defaults(PROTOCOL);
    let mut checked = BTreeSet::new();
    for (key, doc) in &found {
        for (which, c) in [("built-in", &built_in), ("config/tpgd.toml", &shipped)] {
            if let Some(v) = code(key, c) {
                assert_eq!(
                    *doc, v,
                    "docs/protocol.md says `{key}` defaults to {doc}; the {which} default is {v}"
                );
                checked.insert(key.as_str());
            }
        }
    }
    // The ones issue 11 item 19 found wrong must stay stated (and so checked).
    for key in [
        "link_up_timeout_ms",
        "feedback_timeout_ms",
        "silence_timeout_ms",
    ] {
        assert!(
            checked.contains(key),
            "docs/protocol.md no longer states the default of `{key}` (found {found:?})"
        );
    }
    // The link-up's latch limit (§5 "Link-up").
    let s5 = section(PROTOCOL, "## 5. Timing contract");
    let limit = format!(
        "have not cleared {} ms after the first command",
        tpgd::rt::engine::LINK_UP_MAX_MS
    );
    assert!(s5.contains(&limit), "§5 must say: {limit}");
}

#[test]
fn every_fault_reason_the_documents_name_is_the_codes_and_api_md_lists_them_all() {
    let names: BTreeSet<&str> = all_fault_reasons().into_iter().map(|r| r.name()).collect();
    // api.md's `state` bullet lists every reason.
    let b = bullet(API, "`state`:");
    let listed: BTreeSet<&str> = backticked(b)
        .into_iter()
        .map(|w| {
            // `{"sensor_fault": bits}` names the reason with its bits.
            w.strip_prefix("{\"")
                .and_then(|w| w.split('"').next())
                .unwrap_or(w)
        })
        .filter(|w| names.contains(w))
        .collect();
    assert_eq!(
        listed, names,
        "docs/api.md `state` lists {listed:?}; the code's FaultReason names are {names:?}"
    );
    // Every "reason `x`" in either document is one of them.
    for (doc, what) in [(PROTOCOL, "docs/protocol.md"), (API, "docs/api.md")] {
        for (i, _) in doc.match_indices("reason `") {
            let w = doc[i + 8..].split('`').next().unwrap();
            let w = w
                .strip_prefix("{\"")
                .and_then(|w| w.split('"').next())
                .unwrap_or(w);
            assert!(
                names.contains(w),
                "{what} names the fault reason `{w}`, which the code does not have ({names:?})"
            );
        }
    }
}

#[test]
fn the_documented_converter_scaling_is_the_codes() {
    // §2.1's valve-code table: code → volts, to the table's 3 decimals.
    let s21 = section(PROTOCOL, "#### Valve codes");
    assert!(s21.contains("u_v = 10 V × code / 4096"), "{s21}");
    let mut rows = 0;
    for line in s21.lines() {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let (Some(code), Some(volts)) = (
            cells.get(1).and_then(|c| c.parse::<u16>().ok()),
            cells
                .get(2)
                .and_then(|c| c.trim_matches('*').split(' ').next())
                .and_then(|v| v.parse::<f64>().ok()),
        ) else {
            continue;
        };
        let got = DacCode::new(code).unwrap().volts();
        assert!(
            (got - volts).abs() < 5e-4,
            "§2.1: code {code} is {volts} V in the document, {got} V in the code"
        );
        rows += 1;
    }
    assert_eq!(rows, 3, "the table's three rows (0, 2048, 4095)");
    let step = format!("One code step is {:.3} mV", 10_000.0 / 4096.0);
    assert!(s21.contains(&step), "§2.1 must say: {step}");

    // §2.2: the pressure codes scale as the valve codes, 10 V × code / 4096, and the default
    // calibration (0–10 bar over 0–10 V: 100 kPa/V, 0 V at 0 kPa) converts exactly so.
    let s22 = section(PROTOCOL, "### 2.2 Feedback");
    assert!(
        s22.contains("`V = 10 V × code / 4096`") && s22.contains("4095 is 9.998 V, not 10 V"),
        "{s22}"
    );
    let cal = Calibration::new(&CalibrationParams::default()).unwrap();
    for c in 0..=4095u16 {
        let want = 100.0 * 10.0 * f64::from(c) / 4096.0;
        for ch in [cal.pressure_a(), cal.pressure_b()] {
            let got = ch.kpa(AdcCode::new(c).unwrap());
            assert!(
                (got - want).abs() < 1e-9,
                "code {c}: {got} kPa, want {want}"
            );
        }
    }
}

#[test]
fn api_md_names_the_links_counters_and_the_records_columns() {
    // `link.counters`: the names the status carries.
    let b = bullet(API, "`link.counters`");
    let counters = serde_json::to_value(LinkCounters::default()).unwrap();
    let names: Vec<&str> = backticked(b)
        .into_iter()
        .filter(|w| *w != "link.counters" && *w != "status")
        .collect();
    assert!(!names.is_empty(), "{b}");
    for n in &names {
        assert!(
            counters.get(n).is_some(),
            "docs/api.md names the link counter `{n}`; the status has {counters}"
        );
    }
    for old in ["rx_frames", "tx_frames"] {
        assert!(!API.contains(old), "docs/api.md still says `{old}`");
    }
    // `record`: the columns listed are exactly the one sample schema.
    // The section's prose, its code blocks (the example replies) left out.
    let rec = section(API, "### `record`");
    let prose: String = rec.split("```").step_by(2).collect::<Vec<_>>().join("\n");
    let listed: BTreeSet<&str> = backticked(&prose)
        .into_iter()
        .flat_map(|w| w.split(','))
        .map(str::trim)
        .filter(|w| COLUMNS.contains(w))
        .collect();
    let schema: BTreeSet<&str> = COLUMNS.iter().copied().collect();
    assert_eq!(
        listed, schema,
        "docs/api.md `record` lists {listed:?}; the schema is {schema:?}"
    );
}

#[test]
fn api_md_documents_home_and_every_homing_state() {
    use tpgd::control::homing::{HomingPhase, HomingStatus};
    let reqs = section(API, "## Requests");
    assert!(
        reqs.contains("| `home` | `finger` (0–2, optional: all)"),
        "docs/api.md's request table must list `home`"
    );
    let request: tpgd::service::api::Request =
        serde_json::from_str(r#"{"cmd":"home","finger":1}"#).unwrap();
    assert_eq!(request.name(), "home");
    let b = bullet(API, "`homing`:");
    let listed: BTreeSet<&str> = backticked(b)
        .into_iter()
        .map(|w| w.trim_matches('"'))
        .collect();
    for s in [
        HomingStatus::NotHomed,
        HomingStatus::Homing(HomingPhase::Seek),
        HomingStatus::Homing(HomingPhase::Backoff),
        HomingStatus::Homed,
    ] {
        assert!(
            listed.contains(s.name()),
            "docs/api.md `homing` does not list `{}` ({listed:?})",
            s.name()
        );
    }
}

#[test]
fn api_md_names_every_excite_field_segment_kind_and_program_end() {
    use tpgd::control::excite::{ProgramEnd, ProgramSegment, ValveProgram};
    let sec = section(API, "### Open-loop valve programs (`excite`)");
    let words: BTreeSet<&str> = backticked(sec).into_iter().collect();
    // Every field of a full program, as the request spells it.
    let mut program = ValveProgram::relative(vec![
        ProgramSegment::Hold {
            v: 0.0,
            duration_s: 1.0,
        },
        ProgramSegment::Ramp {
            from_v: 0.0,
            to_v: 1.0,
            duration_s: 1.0,
        },
        ProgramSegment::Chirp {
            centre_v: 0.0,
            amplitude_v: 1.0,
            f0_hz: 1.0,
            f1_hz: 2.0,
            duration_s: 1.0,
        },
    ]);
    program.window_min_mm = Some(1.0);
    program.window_max_mm = Some(2.0);
    let json = serde_json::to_value(&program).unwrap();
    let mut names: Vec<String> = json.as_object().unwrap().keys().cloned().collect();
    for s in json["segments"].as_array().unwrap() {
        for (k, v) in s.as_object().unwrap() {
            names.push(if k == "kind" {
                v.as_str().unwrap().to_string()
            } else {
                k.clone()
            });
        }
    }
    names.push(
        serde_json::to_value(tpgd::control::excite::VoltageBase::Absolute)
            .unwrap()
            .as_str()
            .unwrap()
            .into(),
    );
    for n in &names {
        assert!(
            words.contains(n.as_str()),
            "docs/api.md `excite` does not name `{n}` (it names {words:?})"
        );
    }
    for e in [
        ProgramEnd::Completed,
        ProgramEnd::Window,
        ProgramEnd::Speed,
        ProgramEnd::Superseded,
    ] {
        assert!(
            words.contains(e.name()),
            "docs/api.md `excite` does not name the end `{}`",
            e.name()
        );
    }
    // The limits it states are the code's.
    for (what, n) in [
        (
            "1 to 64",
            tpgd::control::excite::MAX_PROGRAM_SEGMENTS as f64,
        ),
        ("(0, 50] Hz", tpgd::control::excite::MAX_CHIRP_HZ),
        ("at most 60 s in all", tpgd::control::excite::MAX_PROGRAM_S),
        (
            "over 10 periods",
            tpgd::control::excite::SPEED_WINDOW_TICKS as f64,
        ),
    ] {
        assert!(sec.contains(what), "docs/api.md `excite` must say {what:?}");
        assert!(
            what.contains(&format!("{n}")),
            "{what:?} is not the code's {n}"
        );
    }
    assert!(
        API.contains("`\"open_loop\"`"),
        "the `state` bullet names open_loop"
    );
}
