//! `tpgd`: the real-time daemon. Argument parsing and a call into `tpgd::daemon`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use tpgd::daemon::{self, DaemonOptions};
use tpgd::demo::DemoOptions;
use tpgd::trajectory::TrajectorySpec;

/// Positions the three fingers of a pneumatic gripper with ACRPPC-FOPID at 1 kHz on a
/// SCHED_FIFO thread. Without --config it runs the embedded default (config/tpgd.toml).
#[derive(Parser, Debug)]
#[command(name = "tpgd", version)]
struct Cli {
    /// Configuration file (TOML, the schema of config/tpgd.toml).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Run against the built-in simulated gripper (the MCU emulator in-process, lockstep).
    #[arg(long)]
    sim: bool,
    /// Run without SCHED_FIFO if it cannot be had (degraded: not for a real gripper).
    #[arg(long)]
    allow_non_rt: bool,
    /// Operator socket path (overrides api.socket); a relative path is taken from the current
    /// directory.
    #[arg(long, value_name = "PATH")]
    socket: Option<PathBuf>,
    /// SCHED_FIFO priority of the RT thread (overrides rt.priority), 1–99.
    #[arg(long, value_name = "P")]
    rt_priority: Option<u8>,
    /// CPU to pin the RT thread to (overrides rt.cpu).
    #[arg(long, value_name = "N")]
    rt_cpu: Option<usize>,
    /// With the simulator: pin its thread to this CPU instead of sharing the RT thread's (for
    /// latency measurements without the emulator on the loop's CPU).
    #[arg(long, value_name = "N")]
    sim_cpu: Option<usize>,
    /// Stop after this many seconds (demos, tests, measurements).
    #[arg(long, value_name = "S")]
    duration_s: Option<f64>,
    /// Write the wake-latency histogram in cyclictest's -h format at exit.
    #[arg(long, value_name = "FILE")]
    latency_hist: Option<PathBuf>,
    /// Write the execution-time histogram in the same format at exit.
    #[arg(long, value_name = "FILE")]
    exec_hist: Option<PathBuf>,
    /// Every finger follows this reference from the first cycle: hold:POS, step:FROM:TO[:AT],
    /// ramp:FROM:TO:DURATION[:START], sine:AMPLITUDE:OFFSET:FREQUENCY[:START] (mm, s, Hz).
    #[arg(long, value_name = "SPEC")]
    trajectory: Option<TrajectorySpec>,
    /// Write every sample of the run as CSV at exit (the lab's columns, per finger).
    #[arg(long, value_name = "FILE")]
    samples_csv: Option<PathBuf>,
    /// Write the per-finger metrics of --trajectory as JSON at exit.
    #[arg(long, value_name = "FILE")]
    metrics_json: Option<PathBuf>,
    /// The metrics cover this many seconds from the first control step (default: the whole run).
    #[arg(long, value_name = "S")]
    metrics_window_s: Option<f64>,
    /// Write the RT statistics and the final status as JSON at exit.
    #[arg(long, value_name = "FILE")]
    summary_json: Option<PathBuf>,
    /// Guided run: release, grip, release, a step test; live status; metrics table and plots.
    #[arg(long)]
    demo: bool,
    /// Where --demo writes its figures and CSVs.
    #[arg(long, value_name = "DIR", default_value = "demo-out")]
    demo_out: PathBuf,
    /// Step size of the demo's step test, mm.
    #[arg(long, value_name = "MM", default_value_t = 30.0)]
    demo_step_mm: f64,
    /// Log filter (tracing EnvFilter syntax); RUST_LOG works too.
    #[arg(long, value_name = "FILTER")]
    log: Option<String>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let default_filter = if cli.demo { "warn" } else { "info" };
    let filter = cli
        .log
        .clone()
        .or_else(|| std::env::var("RUST_LOG").ok())
        .unwrap_or_else(|| default_filter.to_string());
    // Natively to the journal under systemd, plain text elsewhere (tpgd::logging).
    let sink = tpgd::logging::init(
        tpgd::logging::detect(),
        tracing_subscriber::EnvFilter::try_new(&filter)
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter)),
    );
    let duration = match cli.duration_s {
        Some(s) if s.is_finite() && s > 0.0 => Some(std::time::Duration::from_secs_f64(s)),
        Some(s) => {
            eprintln!("tpgd: --duration-s {s}: expected a positive number of seconds");
            return ExitCode::from(2);
        }
        None => None,
    };
    // A relative --socket is what a user types in a shell: resolve it against the current
    // directory here, since the config itself only takes absolute socket paths.
    let socket = match cli
        .socket
        .map(|p| std::path::absolute(&p).map_err(|e| (p, e)))
    {
        Some(Ok(p)) => Some(p),
        Some(Err((p, e))) => {
            eprintln!("tpgd: --socket {}: {e}", p.display());
            return ExitCode::from(2);
        }
        None => None,
    };
    let opts = DaemonOptions {
        config: cli.config,
        sim: cli.sim,
        allow_non_rt: cli.allow_non_rt,
        socket,
        rt_priority: cli.rt_priority,
        rt_cpu: cli.rt_cpu,
        sim_cpu: cli.sim_cpu,
        duration,
        latency_hist: cli.latency_hist,
        exec_hist: cli.exec_hist,
        trajectory: cli.trajectory,
        samples_csv: cli.samples_csv,
        metrics_json: cli.metrics_json,
        metrics_window_s: cli.metrics_window_s,
        summary_json: cli.summary_json,
        demo: cli.demo.then(|| DemoOptions {
            out: cli.demo_out,
            step_mm: cli.demo_step_mm,
            ..DemoOptions::default()
        }),
        rt_probe: None,
    };
    // The operator side (issue 6): API socket, reload on SIGHUP / API / file change.
    let operator = tpgd::service::backend::task(opts.overrides());
    match daemon::run_with(opts, vec![operator]) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            let e = anyhow::Error::new(e);
            // `<3>`: journald stores the line at priority err even if the filter hides errors.
            let prefix = if sink == tpgd::logging::LogSink::Journal {
                "<3>"
            } else {
                ""
            };
            eprintln!("{prefix}tpgd: {e:#}");
            ExitCode::FAILURE
        }
    }
}
