//! tpgctl: the operator's command line for a running tpgd (docs/api.md, docs/operating.md).
//!
//! Every subcommand is one request on the daemon's Unix socket. Exit status: 0 success, 1 the
//! daemon answered with an error, rejected a reload (or applied it only in part), or a local file
//! failed; 2 bad usage (clap); 3 the daemon is not reachable.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
use tpgd::service::api::{self, ClientError, Reply, Request, Trajectory};
use tpgd::service::recorder;

/// `out!` for everything tpgctl writes to stdout: a closed pipe (`tpgctl status | head`, once
/// head has exited) ends tpgctl quietly with status 0 instead of std's `out!` panic on EPIPE
/// (Rust ignores SIGPIPE, so the write fails instead of killing the process).
macro_rules! out {
    ($($arg:tt)*) => { write_stdout(format_args!($($arg)*)) };
}

/// `outln!` through [`out!`].
macro_rules! outln {
    ($($arg:tt)*) => { write_stdout(format_args!("{}\n", format_args!($($arg)*))) };
}

fn write_stdout(args: std::fmt::Arguments<'_>) {
    use std::io::Write as _;
    let mut stdout = std::io::stdout().lock();
    if let Err(e) = stdout.write_fmt(args).and_then(|()| stdout.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("tpgctl: writing to stdout: {e}");
        std::process::exit(1);
    }
}

/// Default socket path (config `[api] socket`).
const DEFAULT_SOCKET: &str = "/run/tpgd/tpgd.sock";

#[derive(Parser, Debug)]
#[command(name = "tpgctl", version, about = "Command and inspect a running tpgd")]
struct Cli {
    /// The daemon's API socket (default: $TPGD_SOCKET, else /run/tpgd/tpgd.sock).
    #[arg(long, global = true, value_name = "PATH")]
    socket: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Debug, Clone, Copy)]
struct JsonFlag {
    /// Print the daemon's reply as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// `record --format`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum FormatArg {
    /// MCAP: the telemetry channels, readable by Foxglove and the `mcap` tools.
    Mcap,
    /// CSV in the sample schema.
    Csv,
}

impl From<FormatArg> for recorder::RecordFormat {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Mcap => recorder::RecordFormat::Mcap,
            FormatArg::Csv => recorder::RecordFormat::Csv,
        }
    }
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Per finger: state, position, reference, error, bound, valve output, pressures, fault;
    /// link and RT statistics.
    Status(JsonFlag),
    /// Hold a position (one finger, or all).
    Move {
        /// Position, mm.
        position_mm: f64,
        /// Finger index 0–2 (default: all).
        #[arg(long, short)]
        finger: Option<usize>,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Every finger to its grip position.
    Grip(JsonFlag),
    /// Every finger to its release position.
    Release(JsonFlag),
    /// Start a trajectory on one finger: step, sine or ramp.
    Trajectory {
        /// Finger index 0–2.
        #[arg(long, short)]
        finger: usize,
        #[command(subcommand)]
        kind: TrajCmd,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Emergency stop: every finger stops with its `[finger.stop] e_stop` reaction, latched until
    /// `reset`.
    ///
    /// Default `safe_output` (IEC 60204-1 category 0/1): the valve goes to the open-loop output
    /// (`stop.null_v`, else `safe_output_v` = 5 V) and the MCU is told ESTOP, which centres the
    /// valves. The closed centre does not hold a pneumatic finger: on the simulated gripper it
    /// creeps ≈ 17 mm in 10 s after an e-stop at 30 mm. With `e_stop = "hold"` on all three fingers
    /// they hold the position measured at the stop (a position loop over a chamber-pressure
    /// loop): 0.28 mm in 10 s on `tpgd --sim`, 0.00 mm on the simulated finger alone. After
    /// `reset`, and at start-up, a finger idles in hold: 0.00 mm in 10 s. Reproduce: `cargo test
    /// --test engine_cycle half_a_millimetre -- --nocapture` and `cargo test --test finger_sim
    /// -- --nocapture`. See docs/operating.md, "Stopping".
    Estop(JsonFlag),
    /// Clear latched faults (one finger, or all and the e-stop), the MCU's latches included.
    ///
    /// A faulted finger goes idle without a reference (command it again); a tracking finger keeps
    /// its reference and an idle one stays idle.
    Reset {
        /// Finger index 0–2 (default: all and the e-stop).
        #[arg(long, short)]
        finger: Option<usize>,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Home one finger or all: drive to the retracted end stop, set the encoder zero there, back
    /// off and hold (`[finger.homing]`, docs/operating.md "Homing"). Waits until homing has
    /// finished and prints each finger's result, or the named fault (exit 1).
    Home {
        /// Finger index 0–2 (default: all).
        #[arg(long, short)]
        finger: Option<usize>,
        /// Give up waiting after this long, s (the daemon's own `homing.timeout_ms` normally ends
        /// it first).
        #[arg(long, default_value_t = 120.0)]
        timeout_s: f64,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Re-read the config and apply it live (like `systemctl reload tpgd`).
    Reload(JsonFlag),
    /// RT latency histograms and counters.
    Stats {
        /// Print the wake-latency histogram in cyclictest's --histogram format.
        #[arg(long, conflicts_with = "json")]
        cyclictest: bool,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Record per-cycle samples to an MCAP (default) or CSV file.
    Record {
        /// Duration, s.
        #[arg(long)]
        seconds: f64,
        /// The file to write (never through a symlink; written beside it, then renamed).
        #[arg(long)]
        out: PathBuf,
        /// File format (docs/recording.md). Default: as the --out extension says (.csv, .mcap),
        /// else mcap.
        #[arg(long, value_enum)]
        format: Option<FormatArg>,
        /// Replace an existing --out file.
        #[arg(long)]
        force: bool,
    },
    /// Sensor and valve checks on one finger or all (docs/operating.md "Checks"): supply
    /// pressure, valve sign, chamber sensors, encoder direction, the valve null and the sensors'
    /// zero and scale. Prints each result; stops at the first finger with a problem, which it
    /// names (exit status 1), leaving the finger in its hold.
    Check {
        /// Finger index 0–2 (default: all, in order).
        #[arg(long, short)]
        finger: Option<usize>,
        /// The supply pressure the regulator is set to, kPa gauge.
        #[arg(long, default_value_t = 600.0)]
        supply_kpa: f64,
        /// The config file the daemon runs (the fingers' soft limits, valve_sign and
        /// calibration). Default: /etc/tpgd/tpgd.toml.
        #[arg(long, default_value = "/etc/tpgd/tpgd.toml")]
        config: PathBuf,
        /// Write the config fragment (`[[finger]]` tables with stop.null_v and the sensor
        /// corrections) here when every check passed.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Replace an existing --out file.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Commission the gripper (docs/commissioning.md): home, check, identify, fit, tune, then show
    /// the proposed config change and the predicted step and sine response; apply it (write the
    /// config file, reload, check the acknowledgement) only with --apply or "y" at the prompt.
    /// Stops at the first step that fails, naming it, with the fingers held.
    Commission {
        /// Only this finger (default: all three, one after another).
        #[arg(long, short)]
        finger: Option<usize>,
        /// Apply the proposal without asking.
        #[arg(long)]
        apply: bool,
        /// The config file to change (default: the one the daemon runs, status.config_file).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the run's files go (new or empty; default commission-<unix time>).
        #[arg(long)]
        dir: Option<PathBuf>,
        /// The tuner's search: "small" (minutes per finger) or "rig" (the better part of an hour).
        #[arg(long, value_enum, default_value = "small")]
        budget: BudgetArg,
    },
    /// Play an open-loop valve program on one finger and wait for its end (docs/api.md
    /// "Open-loop valve programs").
    Excite {
        /// Finger index 0–2.
        #[arg(long, short)]
        finger: usize,
        /// The program as JSON (docs/api.md), or @FILE to read it from FILE.
        program: String,
        /// Return at the acknowledgement instead of waiting for the end.
        #[arg(long)]
        no_wait: bool,
    },
    /// A bounded identification experiment on one finger, recorded at the loop rate to a CSV with
    /// a FILE.json sidecar naming its segments (docs/operating.md "Identification").
    ///
    /// Closed-loop steps both ways at each --step-mm about --centre-mm, short open-loop valve
    /// pulses of each --pulse-v both ways and an open-loop chirp about the finger's null, each
    /// open-loop part guarded (window inside the soft limits, speed) and started from the centre.
    /// Refused on a finger in a fault; any fault stops it, the finger left in its stop reaction.
    /// The defaults take about 29 s.
    Identify {
        /// Finger index 0–2.
        #[arg(long, short)]
        finger: usize,
        /// The CSV file to write (its segments go to FILE.json beside it).
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing --out file.
        #[arg(long)]
        force: bool,
        /// Centre of the steps and start of the open-loop parts, mm.
        #[arg(long, default_value_t = 37.5)]
        centre_mm: f64,
        /// Step amplitudes, mm (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "5,10,20")]
        step_mm: Vec<f64>,
        /// How long each step is held, s.
        #[arg(long, default_value_t = 1.2)]
        step_hold_s: f64,
        /// Valve pulse heights from the null, V (comma-separated; each is pulsed both ways).
        #[arg(long, value_delimiter = ',', default_value = "0.6,1.2")]
        pulse_v: Vec<f64>,
        /// Pulse length, s.
        #[arg(long, default_value_t = 0.04)]
        pulse_s: f64,
        /// Chirp amplitude from the null, V (0: no chirp).
        #[arg(long, default_value_t = 0.25)]
        chirp_v: f64,
        /// Chirp length, s (from 1 to 6 Hz).
        #[arg(long, default_value_t = 4.0)]
        chirp_s: f64,
        /// Speed guard of the open-loop parts, mm/s.
        #[arg(long, default_value_t = 400.0)]
        max_speed_mm_s: f64,
    },
    /// Plot a recording (position vs reference with the bound, valve output, pressures).
    Plot {
        /// The MCAP or CSV file written by `tpgctl record` (told apart by its first bytes).
        file: PathBuf,
        /// The PNG to write (never through a symlink; written beside it, then renamed).
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing --out file.
        #[arg(long)]
        force: bool,
    },
}

/// `tpgctl commission --budget`.
#[derive(clap::ValueEnum, Debug, Clone, Copy)]
enum BudgetArg {
    Small,
    Rig,
}

#[derive(Subcommand, Debug)]
enum TrajCmd {
    /// `from` until `--at`, then `to`.
    Step {
        /// Target, mm.
        to_mm: f64,
        /// Start, mm (default: where the finger is).
        #[arg(long)]
        from_mm: Option<f64>,
        /// Step time, s.
        #[arg(long, default_value_t = 0.0)]
        at_s: f64,
    },
    /// offset + amplitude·sin(2πf·t).
    Sine {
        /// Amplitude, mm.
        #[arg(long)]
        amplitude_mm: f64,
        /// Centre, mm.
        #[arg(long)]
        offset_mm: f64,
        /// Frequency, Hz.
        #[arg(long)]
        frequency_hz: f64,
        /// Start time, s.
        #[arg(long, default_value_t = 0.0)]
        at_s: f64,
    },
    /// Linear from `from` to `to` over `--duration-s`.
    Ramp {
        /// End, mm.
        to_mm: f64,
        /// Ramp time, s.
        #[arg(long)]
        duration_s: f64,
        /// Start, mm (default: where the finger is).
        #[arg(long)]
        from_mm: Option<f64>,
        /// Start time, s.
        #[arg(long, default_value_t = 0.0)]
        at_s: f64,
    },
}

impl TrajCmd {
    fn trajectory(&self) -> Trajectory {
        match *self {
            TrajCmd::Step {
                to_mm,
                from_mm,
                at_s,
            } => Trajectory::Step {
                to_mm,
                from_mm,
                time_s: at_s,
            },
            TrajCmd::Sine {
                amplitude_mm,
                offset_mm,
                frequency_hz,
                at_s,
            } => Trajectory::Sine {
                amplitude_mm,
                offset_mm,
                frequency_hz,
                start_time_s: at_s,
            },
            TrajCmd::Ramp {
                to_mm,
                duration_s,
                from_mm,
                at_s,
            } => Trajectory::Ramp {
                to_mm,
                duration_s,
                from_mm,
                start_time_s: at_s,
            },
        }
    }
}

/// How a run failed, for the exit status.
enum Failure {
    /// The daemon is not reachable (exit 3).
    Unreachable(anyhow::Error),
    /// Anything else (exit 1).
    Other(anyhow::Error),
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Self {
        Failure::Other(e)
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Unreachable(e)) => {
            eprintln!("tpgctl: {e:#}");
            ExitCode::from(3)
        }
        Err(Failure::Other(e)) => {
            eprintln!("tpgctl: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn socket_path(cli: &Cli) -> PathBuf {
    cli.socket
        .clone()
        .or_else(|| std::env::var_os("TPGD_SOCKET").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(DEFAULT_SOCKET))
}

fn check_finger(f: Option<usize>) -> Result<(), Failure> {
    match f {
        Some(i) if i >= api::FINGERS => Err(Failure::Other(anyhow::anyhow!(
            "finger {i}: no such finger (the gripper has fingers 0, 1 and 2)"
        ))),
        _ => Ok(()),
    }
}

fn run(cli: Cli) -> Result<(), Failure> {
    if let Cmd::Plot { file, out, force } = &cli.cmd {
        return plot(file, out, *force).map_err(Failure::Other);
    }
    let socket = socket_path(&cli);
    if let Cmd::Check {
        finger,
        supply_kpa,
        config,
        out,
        force,
        json,
    } = &cli.cmd
    {
        check_finger(*finger)?;
        return check(
            &socket,
            *finger,
            *supply_kpa,
            config,
            out.as_deref(),
            *force,
            json.json,
        );
    }
    if let Cmd::Identify { .. } = &cli.cmd {
        return identify(&socket, &cli.cmd);
    }
    if let Cmd::Commission {
        finger,
        apply,
        config,
        dir,
        budget,
    } = &cli.cmd
    {
        check_finger(*finger)?;
        let args = tpgd::commission::cli::CommissionArgs {
            socket: socket.clone(),
            finger: *finger,
            apply: *apply,
            config: config.clone(),
            dir: dir.clone(),
            budget: match budget {
                BudgetArg::Small => tpgd::commission::lab::LabBudget::Small,
                BudgetArg::Rig => tpgd::commission::lab::LabBudget::Rig,
            },
        };
        return match tpgd::commission::cli::run(&args, |l| outln!("{l}")) {
            Ok(_) => Ok(()),
            Err(tpgd::commission::cli::CliError::Unreachable(e)) => {
                Err(Failure::Unreachable(anyhow::anyhow!("{e}")))
            }
            Err(e) => Err(Failure::Other(anyhow::anyhow!("{e}"))),
        };
    }
    if let Cmd::Excite {
        finger,
        program,
        no_wait,
    } = &cli.cmd
    {
        check_finger(Some(*finger))?;
        return excite(&socket, *finger, program, *no_wait);
    }
    let (request, json) = match &cli.cmd {
        Cmd::Status(j) => (Request::Status {}, j.json),
        Cmd::Move {
            position_mm,
            finger,
            json,
        } => {
            check_finger(*finger)?;
            (
                Request::Move {
                    finger: *finger,
                    position_mm: *position_mm,
                },
                json.json,
            )
        }
        Cmd::Grip(j) => (Request::Grip {}, j.json),
        Cmd::Release(j) => (Request::Release {}, j.json),
        Cmd::Trajectory { finger, kind, json } => {
            check_finger(Some(*finger))?;
            (
                Request::Trajectory {
                    finger: *finger,
                    trajectory: kind.trajectory(),
                },
                json.json,
            )
        }
        Cmd::Estop(j) => (Request::Estop {}, j.json),
        Cmd::Reset { finger, json } => {
            check_finger(*finger)?;
            (Request::Reset { finger: *finger }, json.json)
        }
        Cmd::Home { finger, json, .. } => {
            check_finger(*finger)?;
            (Request::Home { finger: *finger }, json.json)
        }
        Cmd::Reload(j) => (Request::Reload {}, j.json),
        Cmd::Stats { json, .. } => (Request::Stats {}, json.json),
        Cmd::Record {
            seconds,
            out,
            format,
            ..
        } => (
            Request::Record {
                seconds: *seconds,
                format: format.map_or_else(
                    || recorder::RecordFormat::from_extension(out).unwrap_or_default(),
                    Into::into,
                ),
            },
            false,
        ),
        Cmd::Plot { .. }
        | Cmd::Check { .. }
        | Cmd::Identify { .. }
        | Cmd::Excite { .. }
        | Cmd::Commission { .. } => {
            unreachable!("handled above")
        }
    };
    // Before recording for seconds: refuse an --out that must not be written (a symlink, an
    // existing file without --force) and hold the temporary file it will be written to.
    let mut record_out = match &cli.cmd {
        Cmd::Record { out, force, .. } => Some(
            tpgd::service::outfile::OutputFile::create(out, *force)
                .context("the recording's --out")?,
        ),
        _ => None,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    if let (Cmd::Record { out, .. }, Some(file)) = (&cli.cmd, record_out.take()) {
        return rt.block_on(record(&socket, &request, file, out));
    }
    let reply = rt
        .block_on(api::call(&socket, &request))
        .map_err(|e| match e {
            e @ ClientError::Connect { .. } => Failure::Unreachable(e.into()),
            e => Failure::Other(e.into()),
        })?;
    if let Reply::Error(e) = &reply {
        if json {
            print_json(&reply)?;
        }
        return Err(Failure::Other(anyhow::anyhow!(
            "{} refused: {e}",
            request.name()
        )));
    }
    // A reload the daemon rejected (or applied only in part) is an answer, not a transport
    // error, but scripts and `systemctl reload` (ExecReload runs tpgctl) must see it: exit 1.
    let reload_failed = match &reply {
        Reply::Reload(r) if !r.applied => Some(format!(
            "reload rejected, nothing changed: {}",
            r.error.as_deref().unwrap_or("?")
        )),
        Reply::Reload(r) => r
            .error
            .as_ref()
            .map(|e| format!("reload only partly applied: {e}")),
        _ => None,
    };
    let done = |r: Result<(), Failure>| match (r, &reload_failed) {
        (Err(e), _) => Err(e),
        (Ok(()), Some(why)) => Err(Failure::Other(anyhow::anyhow!("{why}"))),
        (Ok(()), None) => Ok(()),
    };
    if let (
        Cmd::Home {
            finger, timeout_s, ..
        },
        Reply::Ack(a),
    ) = (&cli.cmd, &reply)
    {
        if !json {
            outln!("home: started at cycle {}", a.cycle);
        }
        return rt.block_on(wait_homed(&socket, *finger, *timeout_s, json));
    }
    if json {
        return done(print_json(&reply));
    }
    if let Reply::Reload(r) = &reply {
        print_reload(r);
        return done(Ok(()));
    }
    match (&cli.cmd, reply) {
        (_, Reply::Status(s)) => print_status(&s),
        (Cmd::Stats { cyclictest, .. }, Reply::Stats(s)) => {
            if *cyclictest {
                out!("{}", s.cyclictest);
            } else {
                print_stats(&s);
            }
        }
        (_, Reply::Ack(a)) => outln!("{}: applied at cycle {}", a.command, a.cycle),
        (_, other) => {
            return Err(Failure::Other(anyhow::anyhow!(
                "unexpected reply to {}: {other:?}",
                request.name()
            )))
        }
    }
    Ok(())
}

/// `home`: polls `status` until no addressed finger is homing, then prints each one's result.
async fn wait_homed(
    socket: &Path,
    finger: Option<usize>,
    timeout_s: f64,
    json: bool,
) -> Result<(), Failure> {
    let deadline = std::time::Instant::now()
        + std::time::Duration::from_secs_f64(timeout_s.clamp(0.0, 86_400.0));
    let addressed = |i: usize| finger.is_none_or(|f| f == i);
    loop {
        let reply = api::call(socket, &Request::Status {})
            .await
            .map_err(|e| match e {
                e @ ClientError::Connect { .. } => Failure::Unreachable(e.into()),
                e => Failure::Other(e.into()),
            })?;
        let Reply::Status(s) = reply else {
            return Err(Failure::Other(anyhow::anyhow!(
                "unexpected reply to status: {reply:?}"
            )));
        };
        let fingers: Vec<&api::FingerReport> =
            s.fingers.iter().filter(|f| addressed(f.index)).collect();
        let homing = fingers
            .iter()
            .any(|f| f.state == tpgd::finger::FingerState::Homing);
        if !homing {
            if json {
                let v: Vec<serde_json::Value> = fingers
                    .iter()
                    .map(|f| {
                        serde_json::json!({
                            "finger": f.index,
                            "homing": f.homing,
                            "fault": f.fault,
                            "position_mm": f.position_mm,
                        })
                    })
                    .collect();
                outln!("{}", serde_json::Value::Array(v));
            }
            let mut failed = Vec::new();
            for f in &fingers {
                match (&f.fault, f.homing.as_str()) {
                    (None, "homed") => {
                        if !json {
                            outln!(
                                "finger {}: homed, holding at {} mm",
                                f.index,
                                num(f.position_mm, 3)
                            );
                        }
                    }
                    (Some(fault), _) => failed.push(format!("finger {}: {fault}", f.index)),
                    (None, other) => failed.push(format!(
                        "finger {}: stopped without finishing ({other}; aborted by a hold, a \
                         reboot of the MCU or another request)",
                        f.index
                    )),
                }
            }
            if failed.is_empty() {
                return Ok(());
            }
            return Err(Failure::Other(anyhow::anyhow!(
                "homing failed: {} (the finger holds; see docs/operating.md \"Homing\", then \
                 `tpgctl reset` and `tpgctl home` again)",
                failed.join("; ")
            )));
        }
        if std::time::Instant::now() > deadline {
            return Err(Failure::Other(anyhow::anyhow!(
                "home: still homing after {timeout_s} s; the daemon's homing.timeout_ms ends it: \
                 see `tpgctl status`"
            )));
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

fn print_json(reply: &Reply) -> Result<(), Failure> {
    let s = serde_json::to_string_pretty(reply).context("encoding the reply")?;
    outln!("{s}");
    Ok(())
}

fn num(v: Option<f64>, prec: usize) -> String {
    match v {
        Some(x) => format!("{x:.prec$}"),
        None => "-".to_string(),
    }
}

fn state_text(s: &tpgd::finger::FingerState) -> String {
    use tpgd::finger::FingerState::*;
    match s {
        Idle => "idle".into(),
        Tracking => "tracking".into(),
        Homing => "homing".into(),
        OpenLoop => "open_loop".into(),
        Fault(r) => format!("fault({r:?})"),
    }
}

fn print_status(s: &api::StatusReport) {
    outln!(
        "cycle {}  t {:.3} s  feedback {}  e-stop {}",
        s.cycle,
        s.t_s,
        if s.first_feedback { "yes" } else { "waiting" },
        if s.estop { "LATCHED" } else { "off" }
    );
    outln!(
        "{:<6} {:<22} {:<13} {:>9} {:>9} {:>8} {:>8} {:>7} {:>7} {:>8} {:>8} {:>11}  fault",
        "finger",
        "state",
        "homing",
        "pos mm",
        "ref mm",
        "err mm",
        "bound mm",
        "u V",
        "valve V",
        "pA kPa",
        "pB kPa",
        "exits/reop"
    );
    for f in &s.fingers {
        outln!(
            "{:<6} {:<22} {:<13} {:>9} {:>9} {:>8} {:>8} {:>7} {:>7} {:>8} {:>8} {:>11}  {}",
            f.index,
            match &f.stop_reaction {
                Some(r) => format!("{} [{r}]", state_text(&f.state)),
                None => state_text(&f.state),
            },
            if f.homing_required && f.homing != "homed" {
                format!("{} (req)", f.homing)
            } else {
                f.homing.clone()
            },
            num(f.position_mm, 3),
            num(f.reference_mm, 3),
            num(f.error_mm, 3),
            num(f.bound_mm, 3),
            num(f.u_v, 3),
            num(f.valve_v, 3),
            num(f.pa_kpa, 1),
            num(f.pb_kpa, 1),
            format!("{}/{}", f.bound_exits, f.bound_reopens),
            f.fault.as_deref().unwrap_or("-")
        );
    }
    let link: Vec<String> = s
        .link
        .counters
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect();
    outln!(
        "link {} {}  {}",
        s.link.kind,
        if s.link.problem { "PROBLEM" } else { "ok" },
        link.join(" ")
    );
    let m = &s.mcu;
    outln!(
        "mcu version={} faults={} (0x{:02x}) failsafe_ms={} uptime_ms={}{}",
        m.version.as_deref().unwrap_or("-"),
        if m.faults.is_empty() {
            "none".to_string()
        } else {
            m.faults.join("|")
        },
        m.fault_bits,
        m.failsafe_ms.map_or("-".to_string(), |v| v.to_string()),
        m.uptime_ms.map_or("-".to_string(), |v| v.to_string()),
        if m.linking_up { " linking-up" } else { "" }
    );
    outln!(
        "rt cycles={} overruns={} missed={} overrun_fault={} wake {:.1}/{:.1} us (last/max) exec {:.1}/{:.1} us dropped samples={} events={}",
        s.rt.cycles,
        s.rt.overruns,
        s.rt.missed_periods,
        s.rt.overrun_fault,
        s.rt.wake_latency_us,
        s.rt.wake_latency_max_us,
        s.rt.exec_us,
        s.rt.exec_max_us,
        s.rt.samples_dropped,
        s.rt.events_dropped
    );
    match &s.last_reload {
        None => outln!("reload: none yet"),
        Some(r) => print_reload(r),
    }
}

fn print_reload(r: &api::ReloadReport) {
    if r.applied {
        outln!("reload ({}): applied", r.trigger);
    } else {
        outln!(
            "reload ({}): REJECTED, nothing changed: {}",
            r.trigger,
            r.error.as_deref().unwrap_or("?")
        );
    }
    for t in &r.retunes {
        outln!(
            "  finger {}: new controller at cycle {} ({}) [{}]",
            t.finger,
            t.cycle,
            if t.bumpless { "bumpless" } else { "restarted" },
            t.keys.join(", ")
        );
    }
    if !r.needs_restart.is_empty() {
        outln!("  needs restart: {}", r.needs_restart.join(", "));
    }
    if !r.service_keys.is_empty() {
        outln!("  applied by the service: {}", r.service_keys.join(", "));
    }
}

fn print_stats(s: &api::StatsReport) {
    outln!("cycle {}  period {} ns", s.cycle, s.period_ns);
    let pretty = serde_json::to_string_pretty(&s.summary).unwrap_or_default();
    outln!("{pretty}");
    for f in &s.fingers {
        outln!(
            "finger {}: bound exits {}, envelope re-openings {}",
            f.index,
            f.bound_exits,
            f.bound_reopens
        );
    }
    let top = |bins: &[u64]| {
        bins.iter()
            .enumerate()
            .rev()
            .find(|(_, &c)| c > 0)
            .map_or(0, |(i, _)| i)
    };
    outln!(
        "wake latency histogram: {} bins used of {} (1 us each); `tpgctl stats --cyclictest` prints it whole",
        top(&s.wake_latency_bins) + 1,
        s.wake_latency_bins.len()
    );
}

/// `record`: the daemon's pieces go into `file` as they arrive (each is whole CSV lines or
/// MCAP chunks, written at once), so memory stays bounded and a recording cut short (the daemon stopped or was
/// killed) is kept up to its last piece and put in place at `out`, with a non-zero exit.
async fn record(
    socket: &Path,
    request: &Request,
    mut file: tpgd::service::outfile::OutputFile,
    out: &Path,
) -> Result<(), Failure> {
    use std::io::Write as _;
    let mut bytes = 0u64;
    let reply = api::call_streaming(socket, request, |piece| {
        file.write_all(piece)?;
        bytes += piece.len() as u64;
        Ok(())
    })
    .await;
    let keep = |file: tpgd::service::outfile::OutputFile, why: String| {
        let kept = if bytes > 0 {
            match file.commit() {
                Ok(()) => format!("; {} holds the recording up to then", out.display()),
                Err(e) => format!("; keeping what came failed: {e}"),
            }
        } else {
            format!("; nothing came, {} not written", out.display())
        };
        Failure::Other(anyhow::anyhow!("{why}{kept}"))
    };
    match reply {
        Ok(Reply::Record(sum)) => {
            file.commit().context("writing the recording")?;
            outln!(
                "recorded {} rows (one per sample per finger) to {}{}{}",
                sum.rows,
                out.display(),
                if sum.lost_samples + sum.skipped_periods > 0 {
                    format!(
                        " ({} samples lost, {} periods skipped by the RT loop: marked in the \
                         lost_samples and skipped_periods fields)",
                        sum.lost_samples, sum.skipped_periods
                    )
                } else {
                    String::new()
                },
                sum.file.map_or_else(String::new, |f| format!(
                    "; the daemon's copy: {}",
                    f.display()
                ))
            );
            Ok(())
        }
        Ok(Reply::Error(e)) => Err(keep(file, format!("record refused: {e}"))),
        Ok(other) => Err(keep(file, format!("unexpected reply to record: {other:?}"))),
        Err(e @ ClientError::Connect { .. }) => Err(Failure::Unreachable(e.into())),
        Err(ClientError::Closed) => Err(keep(
            file,
            "tpgd closed the connection before the recording ended (stopped or killed?)".into(),
        )),
        Err(e) => Err(keep(file, e.to_string())),
    }
}

fn runtime() -> Result<tokio::runtime::Runtime, Failure> {
    Ok(tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?)
}

fn unreachable_or(e: ClientError) -> Failure {
    match e {
        e @ ClientError::Connect { .. } => Failure::Unreachable(e.into()),
        e => Failure::Other(e.into()),
    }
}

/// `excite`: sends the program, then polls `status` until its end (docs/api.md).
fn excite(socket: &Path, finger: usize, program: &str, no_wait: bool) -> Result<(), Failure> {
    let text = match program.strip_prefix('@') {
        Some(file) => std::fs::read_to_string(file)
            .with_context(|| format!("reading the program from {file}"))?,
        None => program.to_string(),
    };
    let program: tpgd::control::excite::ValveProgram =
        serde_json::from_str(&text).context("the program (docs/api.md \"excite\")")?;
    let request = Request::Excite { finger, program };
    request
        .validate()
        .map_err(|e| anyhow::anyhow!("the program: {e}"))?;
    let rt = runtime()?;
    let ack = match rt
        .block_on(api::call(socket, &request))
        .map_err(unreachable_or)?
    {
        Reply::Ack(a) => a,
        Reply::Error(e) => return Err(anyhow::anyhow!("excite refused: {e}").into()),
        other => return Err(anyhow::anyhow!("unexpected reply to excite: {other:?}").into()),
    };
    outln!(
        "excite: started at cycle {} (request {})",
        ack.cycle,
        ack.id
    );
    if no_wait {
        return Ok(());
    }
    loop {
        let s = match rt
            .block_on(api::call(socket, &Request::Status {}))
            .map_err(unreachable_or)?
        {
            Reply::Status(s) => s,
            other => return Err(anyhow::anyhow!("unexpected reply to status: {other:?}").into()),
        };
        let f = &s.fingers[finger];
        if let Some(p) = f.program.as_ref().filter(|p| p.id == ack.id) {
            if let Some(end) = &p.end {
                outln!(
                    "excite: {end} in segment {} at {} mm; finger {finger} now {}",
                    p.segment,
                    num(f.position_mm, 2),
                    match &f.stop_reaction {
                        Some(r) => format!("{} [{r}]", state_text(&f.state)),
                        None => state_text(&f.state),
                    }
                );
                return if end == "completed" {
                    Ok(())
                } else {
                    Err(anyhow::anyhow!("the program was aborted: {end}").into())
                };
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

fn identify(socket: &Path, cmd: &Cmd) -> Result<(), Failure> {
    let Cmd::Identify {
        finger,
        out,
        force,
        centre_mm,
        step_mm,
        step_hold_s,
        pulse_v,
        pulse_s,
        chirp_v,
        chirp_s,
        max_speed_mm_s,
    } = cmd
    else {
        unreachable!("called for identify")
    };
    check_finger(Some(*finger))?;
    let opts = tpgd::identify::IdentifyOptions {
        finger: *finger,
        centre_mm: *centre_mm,
        step_amplitudes_mm: step_mm.clone(),
        step_hold_s: *step_hold_s,
        pulse_v: pulse_v.clone(),
        pulse_s: *pulse_s,
        chirp_v: *chirp_v,
        chirp_s: *chirp_s,
        max_speed_mm_s: *max_speed_mm_s,
        ..Default::default()
    };
    opts.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    let file = tpgd::service::outfile::OutputFile::create(out, *force)
        .context("the identification's --out")?;
    outln!(
        "identify finger {finger}: about {:.0} s, recorded to {}",
        opts.planned_s(),
        out.display()
    );
    let rt = runtime()?;
    let mut progress = |what: &str| outln!("  {what}");
    match rt.block_on(tpgd::identify::run(socket, &opts, file, out, &mut progress)) {
        Ok(sum) => {
            let open: Vec<String> = sum
                .sidecar
                .segments
                .iter()
                .filter(|m| !m.closed_loop)
                .map(|m| {
                    format!(
                        "{} {:+} V: {}",
                        m.kind,
                        m.v.unwrap_or(0.0),
                        m.end.as_deref().unwrap_or("?")
                    )
                })
                .collect();
            outln!(
                "done: {} rows over {:.1} s of experiment; segments in {}; open loop: {}",
                sum.rows,
                sum.experiment_s,
                sum.sidecar_path.display(),
                open.join(", ")
            );
            Ok(())
        }
        Err(tpgd::identify::IdentifyError::Client { source, during }) => {
            Err(match unreachable_or(source) {
                Failure::Unreachable(e) => Failure::Unreachable(e.context(during)),
                Failure::Other(e) => Failure::Other(e.context(during)),
            })
        }
        Err(e) => Err(anyhow::anyhow!("identify stopped: {e}").into()),
    }
}

fn plot(file: &Path, out: &Path, force: bool) -> anyhow::Result<()> {
    let rec = recorder::read_file(file)?;
    tpgd::service::recorder::plot_png(&rec, out, force)
        .with_context(|| format!("plotting {} to {}", file.display(), out.display()))?;
    outln!("wrote {}", out.display());
    Ok(())
}

/// `tpgctl check`: runs the checks through the daemon and prints each finger's result.
fn check(
    socket: &Path,
    finger: Option<usize>,
    supply_kpa: f64,
    config: &Path,
    out: Option<&Path>,
    force: bool,
    json: bool,
) -> Result<(), Failure> {
    use tpgd::commission::check_live::{check_fingers, LiveError};
    use tpgd::commission::checks::{fragment_toml, CheckParams, CheckRunError};
    let cfg = tpgd::config::Config::load(config)
        .with_context(|| format!("--config {}", config.display()))?;
    let params = CheckParams {
        supply_kpa,
        ..CheckParams::default()
    };
    params
        .validate()
        .map_err(|e| anyhow::anyhow!("--{}", e.to_string().replace('_', "-")))?;
    // Before the experiments: refuse an --out that must not be written.
    let out_file = out
        .map(|o| tpgd::service::outfile::OutputFile::create(o, force))
        .transpose()
        .context("the fragment's --out")?;
    let fingers: Vec<usize> = finger.map_or_else(|| (0..api::FINGERS).collect(), |i| vec![i]);
    let results = match check_fingers(socket, &cfg, &fingers, &params) {
        Ok(r) => r,
        Err(CheckRunError::Rig {
            cause: LiveError::Client(e @ ClientError::Connect { .. }),
            ..
        }) => return Err(Failure::Unreachable(e.into())),
        Err(e) => return Err(Failure::Other(e.into())),
    };
    if json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&results).context("encoding the results")?
        );
    } else {
        for r in &results {
            outln!("{r}");
        }
    }
    let failed: Vec<String> = results
        .iter()
        .flat_map(|r| r.problems.iter().map(|p| p.to_string()))
        .collect();
    if !failed.is_empty() {
        return Err(Failure::Other(anyhow::anyhow!(
            "check failed: {}",
            failed.join("; ")
        )));
    }
    if let Some(mut file) = out_file {
        use std::io::Write as _;
        file.write_all(fragment_toml(api::FINGERS, &results).as_bytes())
            .context("writing the fragment")?;
        file.commit().context("writing the fragment")?;
    }
    Ok(())
}
