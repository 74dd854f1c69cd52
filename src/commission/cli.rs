//! `tpgctl commission`: the wizard ([`super::run`]) on the daemon behind a socket
//! ([`super::live::LiveRig`]) with the simulator's fitter and tuner ([`super::lab::SimLab`]),
//! talking to a terminal.

use std::io::{BufRead as _, IsTerminal as _, Write as _};
use std::path::PathBuf;

use super::lab::{LabBudget, SimLab};
use super::live::LiveRig;
use super::{ApplyMode, Options, Report, Ui, WizardError};

/// `tpgctl commission`'s arguments, parsed.
#[derive(Debug, Clone)]
pub struct CommissionArgs {
    /// The daemon's socket.
    pub socket: PathBuf,
    /// `--finger N`: only that finger (default: all three, one after another).
    pub finger: Option<usize>,
    /// `--apply`: write the config and reload without asking.
    pub apply: bool,
    /// `--config FILE`: the config file to change (default: the one the daemon runs).
    pub config: Option<PathBuf>,
    /// `--dir DIR`: where the run's files go (default `commission-<unix time>`).
    pub dir: Option<PathBuf>,
    /// `--budget`: the tuner's search and validation size.
    pub budget: LabBudget,
}

/// Why `tpgctl commission` failed, for its exit status.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// The daemon is not reachable (tpgctl's exit 3).
    #[error("{0}")]
    Unreachable(String),
    /// A step failed (exit 1).
    #[error("{0}")]
    Wizard(#[from] WizardError),
}

/// The terminal: lines to `out`, questions on stdin when it is a terminal.
pub struct TermUi<F: FnMut(&str)> {
    out: F,
}

impl<F: FnMut(&str)> TermUi<F> {
    /// Lines go to `out` (tpgctl's stdout writer).
    pub fn new(out: F) -> Self {
        Self { out }
    }
}

impl<F: FnMut(&str)> Ui for TermUi<F> {
    fn say(&mut self, text: &str) {
        (self.out)(text);
    }

    fn confirm(&mut self, question: &str) -> Option<bool> {
        let stdin = std::io::stdin();
        if !stdin.is_terminal() {
            return None;
        }
        print!("{question} [y/N] ");
        let _ = std::io::stdout().flush();
        let mut line = String::new();
        stdin.lock().read_line(&mut line).ok()?;
        Some(matches!(line.trim(), "y" | "Y" | "yes" | "YES" | "Yes"))
    }
}

/// Runs the wizard (module doc); `out` gets every line it says.
pub fn run(args: &CommissionArgs, out: impl FnMut(&str)) -> Result<Report, CliError> {
    let mut rig = LiveRig::connect(&args.socket).map_err(|f| CliError::Unreachable(f.problem))?;
    let dir = args.dir.clone().unwrap_or_else(|| {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        PathBuf::from(format!("commission-{t}"))
    });
    let opts = Options {
        fingers: match args.finger {
            Some(i) => vec![i],
            None => (0..crate::protocol::FINGERS).collect(),
        },
        apply: if args.apply {
            ApplyMode::Yes
        } else {
            ApplyMode::Ask
        },
        config: args.config.clone(),
        dir,
    };
    let lab = SimLab::new(args.budget);
    let mut ui = TermUi::new(out);
    Ok(super::run(&opts, &mut rig, &lab, &mut ui)?)
}
