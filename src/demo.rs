//! `tpgd --demo`: the README's first run. Against the running loop (normally `--sim`) it goes
//! through release → grip → release → a step of `step_mm` on all three fingers, showing a live
//! per-finger status line, then prints the lab's metrics table for the step and writes the lab's
//! figures (displacement, error with the prescribed bounds, chamber pressures, indices) and the
//! step's samples into `out`, and shuts the daemon down.
//!
//! Everything goes through the same requests the operator API uses (`EngineCommand`s with
//! acknowledgements) and the same sample stream, so the demo exercises the daemon end to end.

/// A run's own record of samples and per-finger metrics, for the demo and `--samples-csv` / `--metrics-json`.
pub mod run_report;

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Duration;

use crate::control::{ControllerKind, Reference};
use crate::finger::FingerState;
use crate::protocol::FINGERS;
use crate::rt::channels::{EngineCommand, EngineEvent, EngineStatus};
use crate::sim::lab::preset::{InitialState, Preset, Scenario};
use crate::sim::lab::report;
use crate::sim::lab::run::RunResult;

use crate::service::handles::{ServiceHandles, ServiceTask};

use self::run_report::RunRecorder;

/// Demo settings (`--demo-out`, `--demo-step-mm`).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoOptions {
    /// Where the figures, the metrics and the samples go.
    pub out: PathBuf,
    /// Step size of the step test, mm (from each finger's release position).
    pub step_mm: f64,
    /// Seconds of each phase: release, grip, release, step.
    pub phase_s: [f64; 4],
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::from("demo-out"),
            step_mm: 30.0,
            phase_s: [1.0, 2.0, 2.0, 3.0],
        }
    }
}

/// The demo as a service task.
pub fn task(opts: DemoOptions) -> ServiceTask {
    Box::new(move |h| Box::pin(async move { run(h, opts).await }))
}

const ACK: Duration = Duration::from_secs(2);

async fn run(h: ServiceHandles, opts: DemoOptions) {
    match demo(&h, &opts).await {
        Ok(text) => {
            println!("{text}");
            h.request_shutdown();
        }
        Err(e) => h.fail(format!("demo failed: {e}")),
    }
}

async fn demo(h: &ServiceHandles, opts: &DemoOptions) -> Result<String, String> {
    let cfg = h.config_snapshot();
    let period_s = cfg.period_s();
    // Wait for the loop and the first feedback.
    let t0 = tokio::time::Instant::now();
    while !h.status().first_feedback {
        if t0.elapsed() > Duration::from_secs(5) {
            return Err("no feedback from the fingers within 5 s".into());
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let release = cfg.gripper.release_mm;
    let grip = cfg.gripper.grip_mm;
    let step_refs: [Reference; FINGERS] = std::array::from_fn(|i| {
        let to = (release[i] + opts.step_mm).min(cfg.finger[i].limits.soft_max_mm);
        Reference::Step {
            time_s: 0.0,
            from_mm: release[i],
            to_mm: to,
        }
    });
    let mut samples = h.subscribe_samples();
    let phases: [(&str, EngineCommand); 4] = [
        ("release", EngineCommand::release(release)),
        ("grip", EngineCommand::grip(grip)),
        ("release", EngineCommand::release(release)),
        (
            "step",
            EngineCommand::SetReferences {
                references: step_refs.clone().map(Some),
            },
        ),
    ];
    let tty = std::io::stderr().is_terminal();
    let mut step_start = None;
    let mut recorder = RunRecorder::default();
    let mut faults_seen = Vec::new();
    for (k, (name, cmd)) in phases.into_iter().enumerate() {
        recover(h, name, &mut faults_seen).await?;
        let ack = h
            .submit_and_wait(cmd, ACK)
            .await
            .map_err(|e| format!("{name}: {e}"))?;
        let cycle = match ack {
            EngineEvent::Applied { cycle, .. } => cycle,
            other => return Err(format!("{name}: the RT loop answered {other:?}")),
        };
        if k == 3 {
            step_start = Some(cycle);
            recorder = RunRecorder::new(cycle);
        }
        let end = tokio::time::Instant::now() + Duration::from_secs_f64(opts.phase_s[k]);
        let mut show = tokio::time::interval(Duration::from_millis(if tty { 100 } else { 500 }));
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(end) => break,
                _ = show.tick() => live_line(&h.status(), name, tty),
                b = samples.recv() => {
                    if let Ok(batch) = b {
                        if step_start.is_some() {
                            recorder.extend(&batch);
                        }
                    }
                }
            }
        }
    }
    // The last batches of the step.
    tokio::time::sleep(Duration::from_millis(
        2 * u64::from(cfg.telemetry.drain_period_ms),
    ))
    .await;
    while let Ok(batch) = samples.try_recv() {
        recorder.extend(&batch);
    }
    if tty {
        eprintln!();
    }
    let mut text = report_step(h, opts, &step_refs, &recorder, period_s)?;
    for f in faults_seen {
        text.push_str(&format!("\n{f}"));
    }
    Ok(text)
}

/// A fault before a phase (typically stale feedback because the machine delayed the emulator
/// thread beyond the 5 ms feedback timeout) is reported and reset, so the demo goes on.
async fn recover(h: &ServiceHandles, phase: &str, seen: &mut Vec<String>) -> Result<(), String> {
    let s = h.status();
    let faults: Vec<String> = s
        .fingers
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f.state {
            FingerState::Fault(r) => Some(format!("f{i} {}", r.name())),
            _ => None,
        })
        .collect();
    if faults.is_empty() && !s.estop {
        return Ok(());
    }
    seen.push(format!(
        "NOTE: before \"{phase}\" at t = {:.2} s: {} (safe output applied); reset and continued",
        s.t_s,
        faults.join(", ")
    ));
    h.submit_and_wait(
        EngineCommand::Reset {
            target: crate::rt::channels::Target::All,
        },
        ACK,
    )
    .await
    .map_err(|e| format!("reset: {e}"))?;
    // Let the reset handshake with the MCU finish.
    tokio::time::sleep(Duration::from_millis(20)).await;
    Ok(())
}

fn live_line(s: &EngineStatus, phase: &str, tty: bool) {
    let mut line = format!("{phase:<8} t={:>6.2}s", s.t_s);
    for (i, f) in s.fingers.iter().enumerate() {
        let state = match f.state {
            FingerState::Idle => "idle".to_string(),
            FingerState::Tracking => "track".to_string(),
            FingerState::Homing => "homing".to_string(),
            FingerState::OpenLoop => "open".to_string(),
            FingerState::Fault(r) => format!("FAULT {}", r.name()),
        };
        line.push_str(&format!(
            " | f{i} {state:<6} x={:>5.1} r={:>5.1} e={:>+6.2} ρ={:>5.1} mm u={:>4.2}V",
            f.position_mm, f.reference_mm, f.error_mm, f.rho_mm, f.u_v
        ));
    }
    line.push_str(&format!(" | overruns {}", s.rt.overruns));
    let mut err = std::io::stderr();
    if tty {
        let _ = write!(err, "\r\x1b[2K{line}");
    } else {
        let _ = writeln!(err, "{line}");
    }
    let _ = err.flush();
}

fn report_step(
    h: &ServiceHandles,
    opts: &DemoOptions,
    refs: &[Reference; FINGERS],
    recorder: &RunRecorder,
    period_s: f64,
) -> Result<String, String> {
    let cfg = h.config_snapshot();
    let start = recorder.samples().first().map(|s| s.cycle).unwrap_or(0);
    std::fs::create_dir_all(&opts.out).map_err(|e| format!("{}: {e}", opts.out.display()))?;
    let mut results = Vec::new();
    for (i, reference) in refs.iter().enumerate() {
        let m = recorder.metrics(reference, period_s, None);
        let f = &m.fingers[i];
        let samples = recorder.records(period_s, Some(i));
        let fault = recorder
            .samples()
            .iter()
            .find_map(|s| match s.fingers[i].state {
                FingerState::Fault(r) => Some((r, (s.cycle - start) as f64 * period_s)),
                _ => None,
            });
        let max_pressure_kpa = samples
            .iter()
            .map(|r| r.pa_kpa.max(r.pb_kpa))
            .fold(f64::NEG_INFINITY, f64::max);
        results.push(RunResult {
            scenario: "demo-step".into(),
            controller: format!("finger{i}"),
            kind: cfg.finger[i].controller.kind,
            metrics: f.metrics.clone(),
            fault,
            max_pressure_kpa,
            samples,
        });
    }
    let preset = Preset {
        name: "demo".into(),
        description: String::new(),
        seed: cfg.sim.seed,
        plant: Default::default(),
        sensors: Default::default(),
        finger: Default::default(),
        metrics: Default::default(),
        scenarios: vec![Scenario {
            name: "demo-step".into(),
            description: format!("tpgd --demo: {} mm step on all fingers", opts.step_mm),
            duration_s: opts.phase_s[3],
            initial: InitialState::default(),
            reference: refs[0].clone(),
        }],
        controllers: Vec::new(),
        tune: Default::default(),
    };
    crate::sim::lab::draw_figures(&preset, &results, &opts.out).map_err(|e| e.to_string())?;
    report::write_metrics_csv(&opts.out.join("metrics.csv"), &results)
        .map_err(|e| e.to_string())?;
    recorder
        .write_csv(&opts.out.join("samples-demo-step.csv"), period_s)
        .map_err(|e| format!("samples: {e}"))?;
    let kinds: Vec<&str> = cfg
        .finger
        .iter()
        .map(|f| crate::sim::plots::kind_label(f.controller.kind))
        .collect();
    let all_acr = cfg
        .finger
        .iter()
        .all(|f| f.controller.kind == ControllerKind::Acrppc);
    let inside = results
        .iter()
        .all(|r| r.metrics.inside_bounds >= 1.0 && r.fault.is_none());
    Ok(format!(
        "\n{} mm step on all fingers ({}):\n{}\n{}\nfigures and CSVs in {}/ (displacement-demo-step.png, \
         error-demo-step.png, pressure-demo-step.png, indices-demo-step.png, metrics.csv, \
         samples-demo-step.csv)",
        opts.step_mm,
        kinds.join(", "),
        report::metrics_table(&results),
        if inside {
            format!(
                "every finger stayed inside its prescribed bounds at every sample{}",
                if all_acr { " (ACRPPC-FOPID)" } else { "" }
            )
        } else {
            "NOTE: not every finger stayed inside its bounds (see the table)".to_string()
        },
        opts.out.display()
    ))
}
