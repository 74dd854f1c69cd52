//! Issue 6, "What must hold": at least 20 kinds of invalid config, each rejected whole with a
//! message naming the key; the default config and every preset in `config/` load.
//!
//! Each case starts from the documented default (`config/tpgd.toml`), changes one thing through
//! `toml::Value` (so the test follows the file's layout, not a copy of it) and checks that
//! loading fails and the message names the key (and, for ranges, the value).

use tpgd::config::Config;

fn default_value() -> toml::Value {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/tpgd.toml"))
        .expect("config/tpgd.toml");
    toml::from_str(&text).expect("the default config is TOML")
}

/// Walks `path` (`a.b`, `finger[1].limits`) to a mutable table entry.
fn at<'a>(v: &'a mut toml::Value, path: &str) -> &'a mut toml::Value {
    let mut cur = v;
    for part in path.split('.') {
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => (
                n,
                Some(rest.trim_end_matches(']').parse::<usize>().unwrap()),
            ),
            None => (part, None),
        };
        cur = cur
            .get_mut(name)
            .unwrap_or_else(|| panic!("no key {name} in {path}"));
        if let Some(i) = index {
            cur = cur
                .get_mut(i)
                .unwrap_or_else(|| panic!("no [{i}] in {path}"));
        }
    }
    cur
}

fn set(path: &str, value: toml::Value) -> impl Fn(&mut toml::Value) {
    let path = path.to_string();
    move |v| *at(v, &path) = value.clone()
}

fn insert(table: &str, key: &str, value: toml::Value) -> impl Fn(&mut toml::Value) {
    let (table, key) = (table.to_string(), key.to_string());
    move |v| {
        let t = if table.is_empty() { v } else { at(v, &table) };
        t.as_table_mut().unwrap().insert(key.clone(), value.clone());
    }
}

/// The rejection message, or `None` when the mutated config was accepted.
fn rejected(mutate: &dyn Fn(&mut toml::Value)) -> Option<String> {
    let mut v = default_value();
    mutate(&mut v);
    let text = toml::to_string(&v).expect("serialise");
    Config::load_str(&text, "test.toml")
        .err()
        .map(|e| e.to_string())
}

fn f(x: f64) -> toml::Value {
    toml::Value::Float(x)
}
fn i(x: i64) -> toml::Value {
    toml::Value::Integer(x)
}
fn s(x: &str) -> toml::Value {
    toml::Value::String(x.to_string())
}

fn toml_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            toml_files(&path, out);
        } else if path.extension().and_then(|e| e.to_str()) == Some("toml") {
            out.push(path);
        }
    }
}

#[test]
fn the_default_and_every_preset_load() {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config"));
    let mut files = Vec::new();
    toml_files(dir, &mut files);
    let (mut daemon, mut lab) = (0, 0);
    for path in &files {
        let text = std::fs::read_to_string(path).unwrap();
        let v: toml::Value = toml::from_str(&text).unwrap();
        if v.get("finger").is_some() {
            // A daemon configuration ([[finger]] tables).
            Config::load_str(&text, &path.display().to_string())
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            daemon += 1;
        } else {
            // A lab preset (tpg-sim experiment), with its own schema and validation.
            tpgd::sim::lab::Preset::load(path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            lab += 1;
        }
    }
    assert!(daemon >= 1, "no daemon config found in {}", dir.display());
    println!("{daemon} daemon configs and {lab} lab presets load");
    tpgd::config::CheckedConfig::embedded().unwrap();
}

/// (what, mutation, strings the message must contain)
type Case = (
    &'static str,
    Box<dyn Fn(&mut toml::Value)>,
    &'static [&'static str],
);

#[test]
fn at_least_twenty_kinds_of_invalid_config_name_their_key() {
    let cases: Vec<Case> = vec![
        (
            "unknown top-level section",
            Box::new(insert("", "bogus", i(1))),
            &["bogus"],
        ),
        (
            "unknown key in rt",
            Box::new(insert("rt", "perod_us", i(1000))),
            &["perod_us"],
        ),
        (
            "unknown controller key",
            Box::new(insert("finger[0].controller.fopid", "kpp", f(1.0))),
            &["kpp"],
        ),
        (
            "type: string for a number",
            Box::new(set("rt.period_us", s("fast"))),
            &["period_us"],
        ),
        (
            "type: float for an integer",
            Box::new(set("rt.priority", f(49.5))),
            &["priority"],
        ),
        (
            "type: number for a bool",
            Box::new(set("rt.lock_memory", i(1))),
            &["lock_memory"],
        ),
        (
            "priority out of 1..=99",
            Box::new(set("rt.priority", i(120))),
            &["rt.priority", "120"],
        ),
        (
            "period zero",
            Box::new(set("rt.period_us", i(0))),
            &["rt.period_us"],
        ),
        (
            "λ = 9",
            Box::new(set("finger[0].controller.fopid.lambda", f(9.0))),
            &["lambda", "9"],
        ),
        (
            "μ negative",
            Box::new(set("finger[2].controller.fopid.mu", f(-0.5))),
            &["mu"],
        ),
        (
            "ρ0 ≤ ρ∞",
            Box::new(set("finger[1].controller.ac_ppf.rho0_mm", f(1.0))),
            &["rho"],
        ),
        (
            "ρ∞ zero",
            Box::new(set("finger[0].controller.ac_ppf.rho_inf_mm", f(0.0))),
            &["rho_inf_mm"],
        ),
        (
            "t0 not positive",
            Box::new(set("finger[0].controller.ac_ppf.t0_s", f(0.0))),
            &["t0_s"],
        ),
        (
            "negative gain",
            Box::new(set("finger[0].controller.fopid.kp", f(-1.0))),
            &["kp"],
        ),
        (
            "u_min ≥ u_max",
            Box::new(set("finger[0].controller.fopid.u_min_v", f(6.0))),
            &["u_m"],
        ),
        (
            "unknown controller kind",
            Box::new(set("finger[0].controller.kind", s("pid"))),
            &["kind", "pid"],
        ),
        (
            "GL memory zero",
            Box::new(set(
                "finger[0].controller.fopid.method",
                toml::Value::Table(toml::toml! { gl = { memory = 0 } }),
            )),
            &["memory"],
        ),
        (
            "soft_min ≥ soft_max",
            Box::new(set("finger[0].limits.soft_min_mm", f(80.0))),
            &["soft_m"],
        ),
        (
            "pressure limit negative",
            Box::new(set("finger[0].limits.pressure_max_kpa", f(-1.0))),
            &["pressure_max_kpa"],
        ),
        (
            "safe output above 10 V",
            Box::new(set("finger[1].safe_output_v", f(12.0))),
            &["safe_output_v"],
        ),
        (
            "valve_sign not ±1",
            Box::new(set("finger[0].valve_sign", i(2))),
            &["valve_sign"],
        ),
        (
            "missing finger (two of three)",
            Box::new(|v: &mut toml::Value| {
                at(v, "finger").as_array_mut().unwrap().pop();
            }),
            &["finger"],
        ),
        (
            "four fingers",
            Box::new(|v: &mut toml::Value| {
                let a = at(v, "finger").as_array_mut().unwrap();
                let x = a[0].clone();
                a.push(x);
            }),
            &["finger"],
        ),
        (
            "bad link kind",
            Box::new(set("link.kind", s("usb"))),
            &["kind", "usb"],
        ),
        (
            "bad link: silence timeout zero",
            Box::new(set("link.silence_timeout_ms", i(0))),
            &["silence_timeout_ms"],
        ),
        (
            "bad link: baud zero",
            Box::new(set("link.baud", i(0))),
            &["link.baud"],
        ),
        (
            "api socket relative",
            Box::new(set("api.socket", s("tpgd.sock"))),
            &["api.socket"],
        ),
        (
            "debounce out of range",
            Box::new(set("reload.debounce_ms", i(0))),
            &["reload.debounce_ms"],
        ),
        (
            "metrics.listen not an address",
            Box::new(set("metrics.listen", s("localhost"))),
            &["metrics.listen", "localhost", "IP address and port"],
        ),
        (
            "metrics.listen off loopback without allow_remote",
            Box::new(set("metrics.listen", s("0.0.0.0:9464"))),
            &["metrics.listen", "0.0.0.0:9464", "metrics.allow_remote"],
        ),
        (
            "metrics.stats_interval_ms below 100",
            Box::new(set("metrics.stats_interval_ms", i(5))),
            &["metrics.stats_interval_ms", "5"],
        ),
        (
            "metrics: unknown key",
            Box::new(insert("metrics", "port", i(9464))),
            &["port"],
        ),
        (
            "live.listen not an address",
            Box::new(set("live.listen", s("localhost:8765"))),
            &["live.listen", "localhost:8765", "IP address and port"],
        ),
        (
            "live.listen off loopback without allow_remote",
            Box::new(set("live.listen", s("0.0.0.0:8765"))),
            &["live.listen", "0.0.0.0:8765", "live.allow_remote"],
        ),
        (
            "live.decimation 0",
            Box::new(set("live.decimation", i(0))),
            &["live.decimation", "0", "1..=1000"],
        ),
        (
            "live.status_period_ms below 10",
            Box::new(set("live.status_period_ms", i(1))),
            &["live.status_period_ms", "1", "10..=60000 ms"],
        ),
        (
            "live.client_backlog above 65536",
            Box::new(set("live.client_backlog", i(1_000_000))),
            &["live.client_backlog", "1000000", "16..=65536"],
        ),
        (
            "live: unknown key",
            Box::new(insert("live", "port", i(8765))),
            &["port"],
        ),
        (
            "metrics.enabled not a bool",
            Box::new(set("metrics.enabled", s("yes"))),
            &["enabled"],
        ),
        (
            "grip outside the stroke",
            Box::new(set(
                "gripper.grip_mm",
                toml::Value::Array(vec![f(45.0), f(45.0), f(500.0)]),
            )),
            &["grip_mm"],
        ),
        (
            "feedback timeout zero",
            Box::new(set("finger[0].limits.feedback_timeout_ms", f(0.0))),
            &["feedback_timeout_ms"],
        ),
        (
            "bad link: CAN without its keys",
            Box::new(|v: &mut toml::Value| {
                let l = at(v, "link").as_table_mut().unwrap();
                l.clear();
                l.insert("kind".into(), s("can"));
                l.insert("base_id".into(), i(0x101));
            }),
            &["base_id"],
        ),
        (
            "encoder counts zero",
            Box::new(set("finger[0].calibration.encoder.counts_per_rev", i(0))),
            &["counts_per_rev"],
        ),
    ];
    let mut failures = Vec::new();
    for (what, mutate, needles) in &cases {
        let Some(msg) = rejected(mutate.as_ref()) else {
            failures.push(format!("{what}: accepted"));
            continue;
        };
        for n in needles.iter() {
            if !msg.contains(n) {
                failures.push(format!("{what}: message lacks {n:?}: {msg}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(cases.len() >= 20);
}

#[test]
fn messages_speak_the_configs_language() {
    // An operator reads keys, values and documents, never the name of a Rust item.
    let cases: Vec<Case> = vec![
        (
            "mcu_fault_mask with an unknown bit",
            Box::new(set("engine.mcu_fault_mask", i(0x80))),
            &["engine.mcu_fault_mask"],
        ),
        (
            "Table 3's lambda = 9 read literally",
            Box::new(set("finger[0].controller.fopid.lambda", f(9.0))),
            &["lambda"],
        ),
    ];
    for (what, mutate, keys) in cases {
        let msg = rejected(&*mutate).unwrap_or_else(|| panic!("{what}: accepted"));
        assert!(keys.iter().all(|k| msg.contains(k)), "{what}: {msg}");
        for rust in ["::", "McuFaults", "ControllerParams", "paper_acrppc"] {
            assert!(
                !msg.contains(rust),
                "{what}: names a Rust item ({rust}): {msg}"
            );
        }
    }
}

#[test]
fn a_converter_width_other_than_the_wires_is_refused_naming_the_key() {
    // The wire carries 12-bit codes: a 16-bit DAC would produce codes it cannot carry, a 10-bit
    // ADC codes read at the wrong scale. Both are refused with the key, on the host and in [sim].
    for (path, bits) in [
        ("finger[1].calibration.dac.bits", 16),
        ("finger[0].calibration.adc.bits", 10),
        ("finger[2].calibration.dac.bits", 8),
    ] {
        let msg = rejected(&set(path, toml::Value::Integer(bits)))
            .unwrap_or_else(|| panic!("{path} = {bits} accepted"));
        assert_eq!(
            msg,
            format!(
                "test.toml: {path} = {bits} is not allowed: expected 12: the wire carries 12-bit \
                 codes"
            )
        );
    }
    let mut c = Config::embedded().unwrap();
    c.link = tpgd::config::LinkSection::Sim(tpgd::config::SimLinkConfig::default());
    c.sim.fingers[1].calibration.dac.bits = 16;
    let msg = c.check("test.toml").unwrap_err().to_string();
    assert!(
        msg.contains("sim.fingers[1].calibration.dac.bits = 16")
            && msg.contains("the wire carries 12-bit codes"),
        "{msg}"
    );
}

#[test]
fn a_remote_live_view_address_is_accepted_only_when_allowed() {
    let remote = |allow: bool| {
        move |v: &mut toml::Value| {
            *at(v, "live.listen") = s("0.0.0.0:8765");
            *at(v, "live.allow_remote") = toml::Value::Boolean(allow);
        }
    };
    assert!(rejected(&remote(false)).is_some());
    assert_eq!(rejected(&remote(true)), None);
    assert_eq!(rejected(&set("live.listen", s("[::1]:8765"))), None);
}

#[test]
fn a_remote_metrics_address_is_accepted_only_when_allowed() {
    let remote = |allow: bool| {
        move |v: &mut toml::Value| {
            *at(v, "metrics.listen") = s("0.0.0.0:9464");
            *at(v, "metrics.allow_remote") = toml::Value::Boolean(allow);
        }
    };
    assert!(rejected(&remote(false)).is_some());
    assert_eq!(rejected(&remote(true)), None);
    // IPv6 loopback needs nothing more.
    assert_eq!(rejected(&set("metrics.listen", s("[::1]:9464"))), None);
}
