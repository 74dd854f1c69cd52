//! Commissioning a gripper (issue 12): `tpgctl commission`, from a wired-up gripper to fingers
//! tracking inside their bounds (docs/commissioning.md), the checks, and the orchestration that
//! runs them.
//!
//! [`run`] is the wizard. Its steps, each on every selected finger before the next step starts
//! (so a missing supply is found before a minute is spent identifying):
//!
//! 1. **home** ([`Step::Home`]): the fingers seek their retracted end stop and set their zero;
//! 2. **check** ([`Step::Check`]): valve sign, chamber sensors, supply, encoder direction, valve
//!    null and the pressure sensors' zero and scale ([`checks`]);
//! 3. **identify** ([`Step::Identify`]): the bounded excitation experiment, recorded at 1 kHz;
//! 4. **fit** ([`Step::Fit`]): the simulator's plant fitted to the recording (`plant.toml`);
//! 5. **tune** ([`Step::Tune`]): gains tuned on an ensemble centred on the fitted plant, with the
//!    predicted step and 0.25 Hz sine response on it;
//! 6. **propose** ([`Step::Propose`]): the checks' and the tuner's config fragments merged into
//!    the running config file, the unified diff shown ([`apply`]);
//! 7. **apply** ([`Step::Apply`]): only when asked (`--apply`, or "y" at the prompt), the file
//!    written and the daemon's reload acknowledged.
//!
//! The daemon side is a [`Rig`] (the API socket in `tpgctl`; a fake in the tests below), the
//! offline side a [`Lab`] (the fitter and the tuner of `tpg-sim`). A step that fails stops the
//! wizard: the error ([`WizardError`]) names the step, the finger and the problem, and says
//! what every finger is doing now (the wizard asks the rig to hold them first). Each step's wall
//! time is printed and returned ([`Report::timings`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::config::Config;
use crate::finger::FingerConfig;

/// Merging a config fragment into the running config file, the diff, the atomic write and the
/// acknowledged reload.
pub mod apply;
/// The checks through a running daemon (`tpgctl check`).
pub mod check_live;
/// Sensor and valve checks: the pure analysis of the experiments.
pub mod checks;
/// `tpgctl commission` on a terminal.
pub mod cli;
/// The fitter and the tuner as the wizard's lab.
pub mod lab;
/// The wizard's rig on a running daemon (the API socket).
pub mod live;

use apply::{ApplyError, Fragment, Proposal, Reloader};
use checks::FingerCheck;

/// The wizard's steps, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Step {
    /// Reading the running configuration and the daemon's state.
    Prepare,
    /// Homing.
    Home,
    /// Sensor and valve checks.
    Check,
    /// The identification experiment.
    Identify,
    /// Fitting the plant.
    Fit,
    /// Tuning on the fitted plant.
    Tune,
    /// The proposed config change.
    Propose,
    /// Writing it and reloading.
    Apply,
}

impl Step {
    /// The step's name as the operator sees it (the matching tpgctl/tpg-sim subcommand).
    pub fn name(self) -> &'static str {
        match self {
            Step::Prepare => "prepare",
            Step::Home => "home",
            Step::Check => "check",
            Step::Identify => "identify",
            Step::Fit => "fit",
            Step::Tune => "tune",
            Step::Propose => "propose",
            Step::Apply => "apply",
        }
    }
}

impl std::fmt::Display for Step {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a step of the rig or the lab failed: the problem in the operator's words.
#[derive(Debug, Clone, PartialEq)]
pub struct StepFailure {
    /// The finger it concerns (`None`: the whole gripper or the daemon).
    pub finger: Option<usize>,
    /// What is wrong and what to do, naming config keys where there are any.
    pub problem: String,
}

impl StepFailure {
    /// A failure of `finger`.
    pub fn finger(finger: usize, problem: impl Into<String>) -> Self {
        Self {
            finger: Some(finger),
            problem: problem.into(),
        }
    }

    /// A failure of the gripper or the daemon as a whole.
    pub fn gripper(problem: impl Into<String>) -> Self {
        Self {
            finger: None,
            problem: problem.into(),
        }
    }
}

/// The wizard stopped: at which step, on which finger, why, and what the fingers do now.
#[derive(Debug, thiserror::Error)]
#[error(
    "commissioning stopped at step `{step}`{}: {problem}\n{held}",
    finger.map_or(String::new(), |i| format!(", finger {i}"))
)]
pub struct WizardError {
    /// The step that failed.
    pub step: Step,
    /// The finger it failed on.
    pub finger: Option<usize>,
    /// The problem.
    pub problem: String,
    /// Every finger's state after the wizard asked the rig to hold them (one line each).
    pub held: String,
}

/// The running daemon, as the wizard uses it.
pub trait Rig {
    /// The config file the daemon runs (what `reload` re-reads).
    fn config_path(&mut self) -> Result<PathBuf, StepFailure>;
    /// Homes `fingers` (all at once, or one after the other) and waits until each is homed and
    /// holding; a one-line summary per finger.
    fn home(&mut self, fingers: &[usize]) -> Result<Vec<String>, StepFailure>;
    /// Runs the sensor and valve checks on `finger` (checks::run_finger_check on the daemon).
    /// With `may_move`, a finger without room for the drives is first moved to mid-stroke in
    /// closed loop; without, the checks run where it stands (its valve sign may be wrong).
    fn check(&mut self, finger: usize, may_move: bool) -> Result<FingerCheck, StepFailure>;
    /// Runs the identification experiment on `finger`, recording to `out`; a one-line summary.
    fn identify(&mut self, finger: usize, out: &Path) -> Result<String, StepFailure>;
    /// Clears `finger`'s latched fault and parks it open-loop at the closed centre where it can
    /// (its hold would run a finger with a reversed valve away).
    fn clear_fault(&mut self, finger: usize) -> Result<(), StepFailure>;
    /// Makes sure no finger moves: every finger not already stopped is put in its hold (or
    /// stop reaction); one line per finger saying what it does now.
    fn hold(&mut self) -> Vec<String>;
    /// The reload of [`Proposal::apply`].
    fn reloader(&mut self) -> &mut dyn Reloader;
}

/// What a fit produced, for the wizard's report.
#[derive(Debug, Clone, PartialEq)]
pub struct FitSummary {
    /// The fitted plant file.
    pub plant: PathBuf,
    /// The fitter's table (each parameter with its σ, the replay's RMS errors).
    pub table: String,
    /// The replay's RMS position error, mm.
    pub rms_position_mm: f64,
    /// The replay's RMS pressure error, kPa.
    pub rms_pressure_kpa: f64,
}

/// One predicted run on the fitted plant, for the wizard's report.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictedFigures {
    /// Scenario (`step-0s`, `sine-0s`).
    pub scenario: String,
    /// `current` or `proposed`.
    pub gains: String,
    /// IAE, mm·s.
    pub iae_mm_s: f64,
    /// Worst |e|/ρ.
    pub worst_z: f64,
    /// A fault or a limit cycle, in words.
    pub fault: Option<String>,
}

/// What a tune produced, for the wizard.
#[derive(Debug, Clone, PartialEq)]
pub struct TuneSummary {
    /// The config fragment (tuned controller keys of this finger).
    pub fragment: String,
    /// The tuner's summary (budget, validation pass rate).
    pub summary: String,
    /// The predicted step and sine response, current and proposed gains, as a table.
    pub prediction_table: String,
    /// The same as figures.
    pub predicted: Vec<PredictedFigures>,
    /// Plots of the predicted responses, if written.
    pub plots: Vec<PathBuf>,
}

/// The offline side: fitting and tuning (the library functions behind `tpg-sim fit` and
/// `tpg-sim tune --plant`).
pub trait Lab {
    /// Fits `finger` of the recording `record`, writing the plant to `plant` (and a plot beside it).
    fn fit(&self, finger: usize, record: &Path, plant: &Path) -> Result<FitSummary, StepFailure>;
    /// Tunes `finger` (configured as `config`) on the fitted `plant`, writing plots into `dir`.
    fn tune(
        &self,
        finger: usize,
        plant: &Path,
        config: &FingerConfig,
        dir: &Path,
    ) -> Result<TuneSummary, StepFailure>;
}

/// Where the wizard's words go, and how it asks.
pub trait Ui {
    /// One line (or a block) of output.
    fn say(&mut self, text: &str);
    /// Asks a yes/no question; `None`: nobody can answer (not a terminal).
    fn confirm(&mut self, question: &str) -> Option<bool>;
}

/// Whether to apply the proposal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ApplyMode {
    /// `--apply`: write and reload without asking.
    Yes,
    /// Ask (when there is someone to ask), else only show the proposal.
    Ask,
    /// Only show the proposal.
    No,
}

/// The wizard's options.
#[derive(Debug, Clone)]
pub struct Options {
    /// The fingers to commission, in order (`--finger N`: one).
    pub fingers: Vec<usize>,
    /// Apply the proposal?
    pub apply: ApplyMode,
    /// The config file (default: the one the daemon reports).
    pub config: Option<PathBuf>,
    /// Where recordings, fitted plants, fragments and plots are written (created; must be empty).
    pub dir: PathBuf,
}

/// What the wizard did.
#[derive(Debug, Clone)]
pub struct Report {
    /// The config file.
    pub config: PathBuf,
    /// The checks, per finger.
    pub checks: Vec<FingerCheck>,
    /// The fits, per finger.
    pub fits: Vec<(usize, FitSummary)>,
    /// The tunes, per finger.
    pub tunes: Vec<(usize, TuneSummary)>,
    /// The merged fragment (checks and tuner).
    pub fragment: String,
    /// The unified diff proposed ("" when nothing changes).
    pub diff: String,
    /// Applied and acknowledged by the daemon.
    pub applied: Option<apply::Applied>,
    /// Wall time of each step, s, in order (per finger where a step runs per finger).
    pub timings: Vec<(Step, Option<usize>, f64)>,
}

impl Report {
    /// Total wall time, s.
    pub fn total_s(&self) -> f64 {
        self.timings.iter().map(|t| t.2).sum()
    }
}

/// The working directory: created if missing, refused if it holds anything (a previous run's
/// files must not be mixed with this one's) or is a symbolic link.
fn prepare_dir(dir: &Path) -> Result<(), String> {
    match std::fs::symlink_metadata(dir) {
        Ok(m) if m.file_type().is_symlink() => Err(format!(
            "{}: is a symbolic link; give a real directory with --dir",
            dir.display()
        )),
        Ok(m) if !m.is_dir() => Err(format!("{}: exists and is not a directory", dir.display())),
        Ok(_) => {
            let mut entries = std::fs::read_dir(dir)
                .map_err(|e| format!("{}: cannot list it: {e}", dir.display()))?;
            if entries.next().is_some() {
                Err(format!(
                    "{}: is not empty (a previous run's files?); give a new --dir",
                    dir.display()
                ))
            } else {
                Ok(())
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => std::fs::create_dir_all(dir)
            .map_err(|e| format!("{}: cannot create it: {e}", dir.display())),
        Err(e) => Err(format!("{}: {e}", dir.display())),
    }
}

/// A finger that failed to home is a finger whose valve, sensors or supply may be wrong: homing
/// drives by the configured valve sign and detects the stop by chamber B's pressure, so a
/// reversed valve, swapped chamber sensors or a closed supply all end it with a fault that does
/// not say which. The checks' drives tell them apart, so the wizard clears the homing fault and
/// runs them on the finger where it stands (they are bounded by the soft limits in the daemon's
/// reading, which after power-up counts from where the MCU started), and names what they find.
fn diagnose_homing(rig: &mut dyn Rig, ui: &mut dyn Ui, f: StepFailure) -> StepFailure {
    let Some(i) = f.finger else {
        return f;
    };
    ui.say(&format!(
        "[home] finger {i}: {}; running the checks on it to find out why",
        f.problem
    ));
    if let Err(e) = rig.clear_fault(i) {
        return StepFailure::finger(
            i,
            format!(
                "{} (clearing the fault for the checks failed: {})",
                f.problem, e.problem
            ),
        );
    }
    // A finger that moved the wrong way may have its valve sign reversed: a closed loop would
    // run it away, so the checks run where it stands.
    let may_move = !f.problem.contains("homing_wrong_direction");
    match rig.check(i, may_move) {
        Ok(c) if !c.passed() => {
            for l in c.to_string().lines() {
                ui.say(&format!("[home] check: {l}"));
            }
            let found = c
                .problems
                .iter()
                .map(|p| p.to_string())
                .collect::<Vec<_>>()
                .join("; ");
            StepFailure::finger(i, format!("{}; the checks found: {found}", f.problem))
        }
        Ok(_) => StepFailure::finger(
            i,
            format!(
                "{}; the checks found nothing wrong with the valve, sensors, supply or encoder:                  see the homing settings ([finger.homing])",
                f.problem
            ),
        ),
        Err(e) => StepFailure::finger(
            i,
            format!("{} (the checks could not run: {})", f.problem, e.problem),
        ),
    }
}

/// Runs the wizard (module docs).
pub fn run(
    opts: &Options,
    rig: &mut dyn Rig,
    lab: &dyn Lab,
    ui: &mut dyn Ui,
) -> Result<Report, WizardError> {
    let mut timings: Vec<(Step, Option<usize>, f64)> = Vec::new();
    // Every failure: hold the fingers, then say where and why.
    let fail = |rig: &mut dyn Rig, ui: &mut dyn Ui, step: Step, f: StepFailure| -> WizardError {
        let held = rig.hold().join("\n");
        let e = WizardError {
            step,
            finger: f.finger,
            problem: f.problem,
            held,
        };
        ui.say(&format!("{e}"));
        e
    };
    let mut timed = |ui: &mut dyn Ui, step: Step, finger: Option<usize>, t0: Instant| {
        let s = t0.elapsed().as_secs_f64();
        ui.say(&format!(
            "[{step}]{} done in {s:.1} s",
            finger.map_or(String::new(), |i| format!(" finger {i}"))
        ));
        timings.push((step, finger, s));
    };

    // --- prepare
    let t0 = Instant::now();
    if opts.fingers.is_empty() || opts.fingers.iter().any(|&i| i >= crate::protocol::FINGERS) {
        return Err(fail(
            rig,
            ui,
            Step::Prepare,
            StepFailure::gripper(format!(
                "fingers {:?}: expected one or more of 0, 1, 2",
                opts.fingers
            )),
        ));
    }
    if let Err(problem) = prepare_dir(&opts.dir) {
        return Err(fail(rig, ui, Step::Prepare, StepFailure::gripper(problem)));
    }
    let config_path = match &opts.config {
        Some(p) => p.clone(),
        None => match rig.config_path() {
            Ok(p) => p,
            Err(f) => return Err(fail(rig, ui, Step::Prepare, f)),
        },
    };
    let config = match Config::load(&config_path) {
        Ok(c) => c,
        Err(e) => {
            return Err(fail(
                rig,
                ui,
                Step::Prepare,
                StepFailure::gripper(format!("the daemon's config: {e}")),
            ))
        }
    };
    ui.say(&format!(
        "commissioning finger(s) {:?} of the gripper configured by {}; files in {}",
        opts.fingers,
        config_path.display(),
        opts.dir.display()
    ));
    timed(ui, Step::Prepare, None, t0);

    // --- home
    let t0 = Instant::now();
    match rig.home(&opts.fingers) {
        Ok(lines) => lines.iter().for_each(|l| ui.say(&format!("[home] {l}"))),
        Err(f) => {
            let f = diagnose_homing(rig, ui, f);
            return Err(fail(rig, ui, Step::Home, f));
        }
    }
    timed(ui, Step::Home, None, t0);

    // --- check
    let mut check_results = Vec::new();
    for &i in &opts.fingers {
        let t0 = Instant::now();
        let c = match rig.check(i, true) {
            Ok(c) => c,
            Err(f) => return Err(fail(rig, ui, Step::Check, f)),
        };
        for l in c.to_string().lines() {
            ui.say(&format!("[check] {l}"));
        }
        if !c.passed() {
            let problem = c
                .problems
                .iter()
                .map(|p| p.to_string())
                .collect::<Vec<_>>()
                .join("; ");
            return Err(fail(rig, ui, Step::Check, StepFailure::finger(i, problem)));
        }
        check_results.push(c);
        timed(ui, Step::Check, Some(i), t0);
    }

    // --- identify
    let mut records = Vec::new();
    for &i in &opts.fingers {
        let t0 = Instant::now();
        let out = opts.dir.join(format!("identify-finger{i}.csv"));
        match rig.identify(i, &out) {
            Ok(s) => ui.say(&format!("[identify] finger {i}: {s}")),
            Err(f) => return Err(fail(rig, ui, Step::Identify, f)),
        }
        records.push((i, out));
        timed(ui, Step::Identify, Some(i), t0);
    }

    // --- fit
    let mut fits = Vec::new();
    for (i, record) in &records {
        let t0 = Instant::now();
        let plant = opts.dir.join(format!("plant-finger{i}.toml"));
        match lab.fit(*i, record, &plant) {
            Ok(s) => {
                for l in s.table.lines() {
                    ui.say(&format!("[fit] finger {i}: {l}"));
                }
                fits.push((*i, s));
            }
            Err(f) => return Err(fail(rig, ui, Step::Fit, f)),
        }
        timed(ui, Step::Fit, Some(*i), t0);
    }

    // --- tune
    let mut tunes = Vec::new();
    for (i, fit) in &fits {
        let t0 = Instant::now();
        match lab.tune(*i, &fit.plant, &config.finger[*i], &opts.dir) {
            Ok(s) => {
                for l in s.summary.lines() {
                    ui.say(&format!("[tune] finger {i}: {l}"));
                }
                tunes.push((*i, s));
            }
            Err(f) => return Err(fail(rig, ui, Step::Tune, f)),
        }
        timed(ui, Step::Tune, Some(*i), t0);
    }

    // --- propose
    let t0 = Instant::now();
    let mut pieces = vec![(
        "the checks".to_string(),
        checks::fragment_toml(crate::protocol::FINGERS, &check_results),
    )];
    for (i, t) in &tunes {
        pieces.push((format!("the tuner (finger {i})"), t.fragment.clone()));
    }
    let mut fragment = Fragment::from_tables(Vec::new())
        .map_err(|e| fail(rig, ui, Step::Propose, StepFailure::gripper(e.to_string())))?;
    for (origin, text) in &pieces {
        match Fragment::parse(text, origin) {
            Ok(f) => fragment = fragment.merged_with(&f),
            Err(e) => {
                return Err(fail(
                    rig,
                    ui,
                    Step::Propose,
                    StepFailure::gripper(e.to_string()),
                ))
            }
        }
    }
    let fragment_text = fragment.to_toml();
    let fragment_path = opts.dir.join("fragment.toml");
    if let Err(e) = std::fs::write(&fragment_path, &fragment_text) {
        return Err(fail(
            rig,
            ui,
            Step::Propose,
            StepFailure::gripper(format!("{}: {e}", fragment_path.display())),
        ));
    }
    let proposal = match Proposal::new(&config_path, &fragment) {
        Ok(p) => p,
        Err(e) => {
            return Err(fail(
                rig,
                ui,
                Step::Propose,
                StepFailure::gripper(e.to_string()),
            ))
        }
    };
    for (i, t) in &tunes {
        ui.say(&format!(
            "predicted response of finger {i} on its fitted plant (the paper's step and 0.25 Hz sine):"
        ));
        ui.say(t.prediction_table.trim_end());
        for p in &t.plots {
            ui.say(&format!("  plot: {}", p.display()));
        }
    }
    let diff = proposal.diff_text();
    if proposal.is_noop() {
        ui.say("the proposal changes nothing in the config file");
    } else {
        ui.say(&format!("proposed change to {}:", config_path.display()));
        ui.say(diff.trim_end());
        for (i, how) in proposal.retunes() {
            ui.say(&format!(
                "a reload swaps finger {i}'s controller live ({how})"
            ));
        }
        if !proposal.diff.needs_restart.is_empty() {
            ui.say(&format!(
                "these keys take effect only after a restart of tpgd (the reload reports them and \
                 leaves them): {}",
                proposal.diff.needs_restart.join(", ")
            ));
        }
    }
    timed(ui, Step::Propose, None, t0);

    // --- apply
    let go = match opts.apply {
        ApplyMode::Yes => true,
        ApplyMode::No => false,
        ApplyMode::Ask if proposal.is_noop() => false,
        ApplyMode::Ask => ui
            .confirm(&format!(
                "write {} and reload tpgd now?",
                config_path.display()
            ))
            .unwrap_or(false),
    };
    let mut applied = None;
    if go && !proposal.is_noop() {
        let t0 = Instant::now();
        match proposal.apply(rig.reloader()) {
            Ok(a) => {
                for t in &a.report.retunes {
                    ui.say(&format!(
                        "[apply] finger {}: new controller at cycle {} ({})",
                        t.finger,
                        t.cycle,
                        if t.bumpless { "bumpless" } else { "restarted" }
                    ));
                }
                if !a.report.needs_restart.is_empty() {
                    ui.say(&format!(
                        "[apply] restart tpgd to apply: {}",
                        a.report.needs_restart.join(", ")
                    ));
                }
                applied = Some(a);
            }
            Err(e) => {
                let finger = match &e {
                    ApplyError::NotAcknowledged { .. } => None,
                    _ => None,
                };
                return Err(fail(
                    rig,
                    ui,
                    Step::Apply,
                    StepFailure {
                        finger,
                        problem: e.to_string(),
                    },
                ));
            }
        }
        timed(ui, Step::Apply, None, t0);
    } else if !proposal.is_noop() {
        ui.say(&format!(
            "not applied; to apply: `tpgctl commission --apply` again, or merge {} into {} and \
             `tpgctl reload`",
            fragment_path.display(),
            config_path.display()
        ));
    }
    let report = Report {
        config: config_path,
        checks: check_results,
        fits,
        tunes,
        fragment: fragment_text,
        diff,
        applied,
        timings,
    };
    ui.say(&format!(
        "commissioning took {:.1} s in all",
        report.total_s()
    ));
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DEFAULT_CONFIG_TOML;
    use crate::service::api::{ReloadReport, RetuneReport};
    use std::cell::RefCell;

    /// What the fake rig and lab were asked, in order.
    type Log = std::rc::Rc<RefCell<Vec<String>>>;

    struct FakeRig {
        log: Log,
        config: PathBuf,
        fail: Option<(Step, usize, String)>,
        check_problem: Option<checks::CheckProblem>,
        reload: FakeReloader,
    }

    struct FakeReloader {
        log: Log,
        config: PathBuf,
        applied: bool,
    }

    impl Reloader for FakeReloader {
        fn reload(&mut self) -> Result<ReloadReport, String> {
            self.log.borrow_mut().push("reload".into());
            Ok(ReloadReport {
                trigger: "api".into(),
                applied: self.applied,
                error: (!self.applied).then(|| "refused for the test".to_string()),
                retunes: vec![RetuneReport {
                    finger: 1,
                    cycle: 42,
                    bumpless: true,
                    keys: vec![],
                }],
                needs_restart: vec![],
                service_keys: vec![],
                unix_time_s: 0.0,
            })
        }
        fn running_controllers(&mut self) -> Result<Vec<Option<serde_json::Value>>, String> {
            let c = Config::load(&self.config).map_err(|e| e.to_string())?;
            Ok(c.finger
                .iter()
                .map(|f| serde_json::to_value(&f.controller).ok())
                .collect())
        }
    }

    impl FakeRig {
        fn failing(&self, step: Step, finger: usize) -> Result<(), StepFailure> {
            match &self.fail {
                Some((s, f, why)) if *s == step && *f == finger => {
                    Err(StepFailure::finger(finger, why.clone()))
                }
                _ => Ok(()),
            }
        }
    }

    fn check_of(finger: usize, problem: Option<checks::CheckProblem>) -> FingerCheck {
        FingerCheck {
            finger,
            drives: None,
            null: None,
            stop: None,
            pressure_a: None,
            pressure_b: None,
            problems: problem.into_iter().collect(),
            notes: vec![],
            elapsed_s: 0.0,
        }
    }

    impl Rig for FakeRig {
        fn config_path(&mut self) -> Result<PathBuf, StepFailure> {
            Ok(self.config.clone())
        }
        fn home(&mut self, fingers: &[usize]) -> Result<Vec<String>, StepFailure> {
            self.log.borrow_mut().push(format!("home {fingers:?}"));
            for &i in fingers {
                self.failing(Step::Home, i)?;
            }
            Ok(fingers
                .iter()
                .map(|i| format!("finger {i}: homed"))
                .collect())
        }
        fn check(&mut self, finger: usize, may_move: bool) -> Result<FingerCheck, StepFailure> {
            self.log.borrow_mut().push(format!(
                "check {finger}{}",
                if may_move { "" } else { " in place" }
            ));
            self.failing(Step::Check, finger)?;
            Ok(check_of(finger, self.check_problem.clone()))
        }
        fn identify(&mut self, finger: usize, out: &Path) -> Result<String, StepFailure> {
            self.log.borrow_mut().push(format!("identify {finger}"));
            self.failing(Step::Identify, finger)?;
            std::fs::write(out, "rows").unwrap();
            Ok("recorded".into())
        }
        fn clear_fault(&mut self, finger: usize) -> Result<(), StepFailure> {
            self.log.borrow_mut().push(format!("reset {finger}"));
            Ok(())
        }
        fn hold(&mut self) -> Vec<String> {
            self.log.borrow_mut().push("hold".into());
            (0..3).map(|i| format!("finger {i}: idle [hold]")).collect()
        }
        fn reloader(&mut self) -> &mut dyn Reloader {
            &mut self.reload
        }
    }

    struct FakeLab {
        log: Log,
        fail: Option<(Step, usize)>,
    }

    impl Lab for FakeLab {
        fn fit(
            &self,
            finger: usize,
            record: &Path,
            plant: &Path,
        ) -> Result<FitSummary, StepFailure> {
            self.log.borrow_mut().push(format!("fit {finger}"));
            assert!(
                record.exists(),
                "the fit gets the identify step's recording"
            );
            if self.fail == Some((Step::Fit, finger)) {
                return Err(StepFailure::finger(finger, "replay diverged"));
            }
            Ok(FitSummary {
                plant: plant.to_path_buf(),
                table: "supply 450 kPa".into(),
                rms_position_mm: 0.2,
                rms_pressure_kpa: 5.0,
            })
        }
        fn tune(
            &self,
            finger: usize,
            _plant: &Path,
            _config: &FingerConfig,
            _dir: &Path,
        ) -> Result<TuneSummary, StepFailure> {
            self.log.borrow_mut().push(format!("tune {finger}"));
            if self.fail == Some((Step::Tune, finger)) {
                return Err(StepFailure::finger(finger, "validation 40 % < 90 %"));
            }
            let mut frag = String::new();
            for i in 0..3 {
                frag.push_str("[[finger]]\n");
                if i == finger {
                    frag.push_str("[finger.controller.fopid]\nkp = 0.25\n");
                }
            }
            Ok(TuneSummary {
                fragment: frag,
                summary: "tuned".into(),
                prediction_table: "step-0s proposed IAE 3.0".into(),
                predicted: vec![],
                plots: vec![],
            })
        }
    }

    struct Quiet(Vec<String>, Option<bool>);
    impl Ui for Quiet {
        fn say(&mut self, text: &str) {
            self.0.push(text.to_string());
        }
        fn confirm(&mut self, _q: &str) -> Option<bool> {
            self.1
        }
    }

    fn setup(
        fail: Option<(Step, usize, String)>,
        lab_fail: Option<(Step, usize)>,
    ) -> (tempfile::TempDir, FakeRig, FakeLab, Log, Options) {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("tpgd.toml");
        std::fs::write(&config, DEFAULT_CONFIG_TOML).unwrap();
        let log: Log = Default::default();
        let rig = FakeRig {
            log: log.clone(),
            config: config.clone(),
            fail,
            check_problem: None,
            reload: FakeReloader {
                log: log.clone(),
                config,
                applied: true,
            },
        };
        let lab = FakeLab {
            log: log.clone(),
            fail: lab_fail,
        };
        let opts = Options {
            fingers: vec![1],
            apply: ApplyMode::Yes,
            config: None,
            dir: dir.path().join("work"),
        };
        (dir, rig, lab, log, opts)
    }

    #[test]
    fn the_steps_run_in_order_and_the_applied_proposal_is_the_tuned_gain() {
        let (_d, mut rig, lab, log, opts) = setup(None, None);
        let mut ui = Quiet(vec![], None);
        let r = run(&opts, &mut rig, &lab, &mut ui).unwrap();
        assert_eq!(
            *log.borrow(),
            [
                "home [1]",
                "check 1",
                "identify 1",
                "fit 1",
                "tune 1",
                "reload"
            ]
        );
        assert!(r.applied.is_some());
        let c = Config::load(&r.config).unwrap();
        assert_eq!(c.finger[1].controller.fopid.kp, 0.25);
        assert!(r.diff.contains("+kp = 0.25"), "{}", r.diff);
        let steps: Vec<Step> = r.timings.iter().map(|t| t.0).collect();
        assert_eq!(
            steps,
            [
                Step::Prepare,
                Step::Home,
                Step::Check,
                Step::Identify,
                Step::Fit,
                Step::Tune,
                Step::Propose,
                Step::Apply
            ]
        );
        let text = ui.0.join("\n");
        assert!(text.contains("[tune] finger 1 done in"), "{text}");
        assert!(text.contains("step-0s proposed IAE 3.0"), "{text}");
        // The work directory holds the run's files; a second run refuses it.
        assert!(opts.dir.join("fragment.toml").exists());
        let e = run(&opts, &mut rig, &lab, &mut ui).unwrap_err();
        assert_eq!(e.step, Step::Prepare);
        assert!(e.problem.contains("is not empty"), "{e}");
    }

    #[test]
    fn without_apply_nothing_is_written_and_nobody_asked_means_no() {
        for mode in [ApplyMode::No, ApplyMode::Ask] {
            let (_d, mut rig, lab, log, mut opts) = setup(None, None);
            opts.apply = mode;
            let before = std::fs::read_to_string(&rig.config).unwrap();
            let mut ui = Quiet(vec![], None);
            let r = run(&opts, &mut rig, &lab, &mut ui).unwrap();
            assert!(r.applied.is_none());
            assert!(!log.borrow().contains(&"reload".to_string()));
            assert_eq!(std::fs::read_to_string(&rig.config).unwrap(), before);
            assert!(ui.0.join("\n").contains("not applied"), "{:?}", ui.0);
        }
        // "y" at the prompt applies.
        let (_d, mut rig, lab, log, mut opts) = setup(None, None);
        opts.apply = ApplyMode::Ask;
        let r = run(&opts, &mut rig, &lab, &mut Quiet(vec![], Some(true))).unwrap();
        assert!(r.applied.is_some());
        assert!(log.borrow().contains(&"reload".to_string()));
    }

    #[test]
    fn every_failing_step_stops_the_wizard_naming_it_and_holds_the_fingers() {
        // (rig failure, lab failure, the step named, a line the log must show)
        type Case = (
            Option<(Step, usize, String)>,
            Option<(Step, usize)>,
            Step,
            &'static str,
        );
        let cases: Vec<Case> = vec![
            (
                Some((Step::Home, 1, "homing_timeout".into())),
                None,
                Step::Home,
                "check 1",
            ),
            (
                Some((Step::Check, 1, "socket".into())),
                None,
                Step::Check,
                "check 1",
            ),
            (
                Some((Step::Identify, 1, "refused".into())),
                None,
                Step::Identify,
                "identify 1",
            ),
            (None, Some((Step::Fit, 1)), Step::Fit, "fit 1"),
            (None, Some((Step::Tune, 1)), Step::Tune, "tune 1"),
        ];
        for (rig_fail, lab_fail, step, last) in cases {
            let (_d, mut rig, lab, log, opts) = setup(rig_fail, lab_fail);
            let before = std::fs::read_to_string(&rig.config).unwrap();
            let e = run(&opts, &mut rig, &lab, &mut Quiet(vec![], None)).unwrap_err();
            assert_eq!(e.step, step, "{e}");
            assert_eq!(e.finger, Some(1), "{e}");
            let msg = e.to_string();
            assert!(
                msg.starts_with(&format!(
                    "commissioning stopped at step `{step}`, finger 1: "
                )),
                "{msg}"
            );
            assert!(msg.contains("finger 2: idle [hold]"), "{msg}");
            let l = log.borrow();
            assert_eq!(l[l.len() - 2], last, "{l:?}");
            assert_eq!(l[l.len() - 1], "hold", "{l:?}");
            assert_eq!(std::fs::read_to_string(&rig.config).unwrap(), before);
        }
    }

    #[test]
    fn a_check_problem_stops_the_wizard_with_that_problem_named() {
        let (_d, mut rig, lab, log, opts) = setup(None, None);
        rig.check_problem = Some(checks::CheckProblem::ReversedValveSign {
            finger: 1,
            configured: 1,
            found: -1,
        });
        let e = run(&opts, &mut rig, &lab, &mut Quiet(vec![], None)).unwrap_err();
        assert_eq!(e.step, Step::Check);
        assert!(e.problem.contains("reversed valve sign"), "{e}");
        assert!(e.problem.contains("finger[1].valve_sign = -1"), "{e}");
        assert_eq!(*log.borrow(), ["home [1]", "check 1", "hold"]);
    }

    #[test]
    fn a_failed_homing_is_diagnosed_by_the_checks_and_their_problem_named() {
        let (_d, mut rig, lab, log, opts) = setup(
            Some((Step::Home, 1, "homing faulted: homing_timeout".into())),
            None,
        );
        rig.check_problem = Some(checks::CheckProblem::NoSupply {
            finger: 1,
            max_kpa: 3.0,
            need_kpa: 120.0,
            supply_kpa: 600.0,
        });
        let e = run(&opts, &mut rig, &lab, &mut Quiet(vec![], None)).unwrap_err();
        assert_eq!(e.step, Step::Home);
        assert_eq!(e.finger, Some(1));
        assert!(e.problem.contains("homing_timeout"), "{e}");
        assert!(
            e.problem
                .contains("the checks found: finger 1: no supply pressure"),
            "{e}"
        );
        assert_eq!(*log.borrow(), ["home [1]", "reset 1", "check 1", "hold"]);
        // A finger that moved the wrong way is checked where it stands (no closed loop).
        let (_d, mut rig, lab, log, opts) = setup(
            Some((
                Step::Home,
                1,
                "homing faulted: homing_wrong_direction".into(),
            )),
            None,
        );
        run(&opts, &mut rig, &lab, &mut Quiet(vec![], None)).unwrap_err();
        assert_eq!(
            *log.borrow(),
            ["home [1]", "reset 1", "check 1 in place", "hold"]
        );
        // Checks that pass: the homing settings are named instead.
        let (_d, mut rig, lab, _log, opts) = setup(
            Some((Step::Home, 1, "homing faulted: homing_timeout".into())),
            None,
        );
        let e = run(&opts, &mut rig, &lab, &mut Quiet(vec![], None)).unwrap_err();
        assert!(e.problem.contains("[finger.homing]"), "{e}");
    }

    #[test]
    fn a_refused_reload_stops_at_apply_and_leaves_the_file_as_it_was() {
        let (_d, mut rig, lab, _log, opts) = setup(None, None);
        rig.reload.applied = false;
        let before = std::fs::read_to_string(&rig.config).unwrap();
        let e = run(&opts, &mut rig, &lab, &mut Quiet(vec![], None)).unwrap_err();
        assert_eq!(e.step, Step::Apply);
        assert!(e.problem.contains("refused for the test"), "{e}");
        assert!(e.problem.contains("previous"), "{e}");
        assert_eq!(std::fs::read_to_string(&rig.config).unwrap(), before);
    }
}
