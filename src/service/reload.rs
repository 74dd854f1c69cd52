//! What starts a live retune: SIGHUP (`systemctl reload tpgd`), the `reload` API request, a
//! live-view client's `setParameters` (`service::live`: an edit of the running configuration,
//! [`plan_edit`]) and — when `[reload] watch_file = true` — a change of the config file itself.
//!
//! The file watcher (the `notify` crate, inotify on Linux) watches the file's *directory*,
//! because editors and `install`/`cp --remove-destination` replace a file by renaming a new one
//! over it, which ends a watch on the old inode. Events for other names in the directory are
//! ignored. A burst of events (write, chmod, rename: one save is several) is debounced, and the
//! watcher waits for the writer to finish: one trigger fires once there has been no event for
//! `debounce_ms`, the file's size and mtime did not change over that quiet time, and no writer
//! holds the file open (a write or create not yet followed by inotify's close-write; a rename
//! over the name brings a complete file). A writer that pauses between chunks longer than
//! `debounce_ms` is therefore waited for; one that keeps the file open without writing for
//! [`WRITER_QUIET_MAX`] is taken as done.
//!
//! Whatever the trigger, a reload refuses a file that drops keys the running file wrote out
//! ([`PlanError::Vanished`]): a file cut short parses, and its missing keys would silently take
//! their built-in defaults.
//!
//! Triggers go into a bounded tokio channel; the reload task takes them one at a time, so two
//! reloads never interleave. The reload itself (parse → validate → diff → build controllers →
//! swap → acknowledge) is done by the reload worker (`service::reload_worker`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use tokio::sync::mpsc;

/// What asked for a reload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    /// SIGHUP.
    Sighup,
    /// The `reload` API request.
    Api,
    /// The watched config file changed.
    File,
    /// A live-view client set parameters (an edit of the running configuration, no file).
    Parameters,
}

impl Trigger {
    /// As reported in `ReloadReport::trigger`.
    pub fn name(self) -> &'static str {
        match self {
            Trigger::Sighup => "sighup",
            Trigger::Api => "api",
            Trigger::File => "file",
            Trigger::Parameters => "parameters",
        }
    }
}

/// Why the file watcher could not start.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    /// The path has no file name or parent directory.
    #[error("reload.watch_file: {path}: not a file path")]
    NotAFile {
        /// The config path.
        path: PathBuf,
    },
    /// inotify refused (limits, permissions, a missing directory).
    #[error("reload.watch_file: watching {dir}: {source}")]
    Notify {
        /// The directory.
        dir: PathBuf,
        /// notify's error.
        #[source]
        source: notify::Error,
    },
}

/// How long the watcher waits for a writer that keeps the file open without writing before it
/// reloads anyway (a lost close event must not switch reloads on change off for good).
pub const WRITER_QUIET_MAX: Duration = Duration::from_secs(60);

/// What the watcher heard about the config file's name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FileEvent {
    /// Created, or data written, through an open file (`open(O_CREAT|O_TRUNC)`, `write`): a
    /// writer may still be at it.
    Written,
    /// A file opened for writing was closed (inotify `IN_CLOSE_WRITE`).
    WriterClosed,
    /// A whole file was renamed over the name (editors, `install`): complete at once.
    Replaced,
    /// Anything else (mode change, removal).
    Other,
}

impl FileEvent {
    fn of(kind: &notify::EventKind) -> Option<Self> {
        use notify::event::{AccessKind, AccessMode, ModifyKind, RenameMode};
        use notify::EventKind;
        Some(match kind {
            EventKind::Access(AccessKind::Close(AccessMode::Write)) => FileEvent::WriterClosed,
            EventKind::Access(_) => return None,
            EventKind::Create(_) | EventKind::Modify(ModifyKind::Data(_)) => FileEvent::Written,
            EventKind::Modify(ModifyKind::Name(RenameMode::To | RenameMode::Both)) => {
                FileEvent::Replaced
            }
            _ => FileEvent::Other,
        })
    }

    fn leaves_writer_open(self) -> bool {
        self.writer_open_after(false)
    }

    /// Whether a writer holds the file open after this event, given whether one did before.
    fn writer_open_after(self, open: bool) -> bool {
        match self {
            FileEvent::Written => true,
            FileEvent::WriterClosed | FileEvent::Replaced => false,
            FileEvent::Other => open,
        }
    }
}

/// Size, mtime and inode of `path` (following a symlink, as the reload's read does), `None` if
/// it cannot be had.
fn stat_of(path: &Path) -> Option<(u64, std::time::SystemTime, u64)> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()?, m.ino()))
}

/// A running file watcher; dropping it stops watching.
pub struct FileWatcher {
    _watcher: notify::RecommendedWatcher,
    _task: tokio::task::JoinHandle<()>,
}

impl std::fmt::Debug for FileWatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FileWatcher")
    }
}

/// Watches `config` and sends [`Trigger::File`] into `out` `debounce` after the last change.
/// Must be called inside a tokio runtime.
pub fn watch_file(
    config: &Path,
    debounce: Duration,
    out: mpsc::Sender<Trigger>,
) -> Result<FileWatcher, WatchError> {
    use notify::{RecursiveMode, Watcher};

    let abs = if config.is_absolute() {
        config.to_path_buf()
    } else {
        std::env::current_dir()
            .map(|d| d.join(config))
            .unwrap_or_else(|_| config.to_path_buf())
    };
    let (Some(dir), Some(name)) = (abs.parent(), abs.file_name()) else {
        return Err(WatchError::NotAFile { path: abs.clone() });
    };
    let dir = dir.to_path_buf();
    let name = name.to_os_string();
    // The notify callback runs on notify's own thread: it only forwards what happened.
    let (tick_tx, mut tick_rx) = mpsc::unbounded_channel::<FileEvent>();
    let mut watcher =
        notify::recommended_watcher(move |res: notify::Result<notify::Event>| match res {
            Ok(ev) => {
                let ours = ev
                    .paths
                    .iter()
                    .any(|p| p.file_name() == Some(name.as_os_str()));
                if let Some(e) = ours.then(|| FileEvent::of(&ev.kind)).flatten() {
                    let _ = tick_tx.send(e);
                }
            }
            Err(e) => tracing::warn!("reload: file watcher: {e}"),
        })
        .map_err(|source| WatchError::Notify {
            dir: dir.clone(),
            source,
        })?;
    watcher
        .watch(&dir, RecursiveMode::NonRecursive)
        .map_err(|source| WatchError::Notify {
            dir: dir.clone(),
            source,
        })?;
    let task = tokio::spawn(async move {
        while let Some(first) = tick_rx.recv().await {
            let mut writing = first.leaves_writer_open();
            let mut last_event = tokio::time::Instant::now();
            // Debounce: quiet for `debounce`, no writer holding the file open (or none heard
            // of for WRITER_QUIET_MAX) and the size and mtime unchanged over the quiet time.
            loop {
                let before = stat_of(&abs);
                match tokio::time::timeout(debounce, tick_rx.recv()).await {
                    Ok(Some(e)) => {
                        writing = e.writer_open_after(writing);
                        last_event = tokio::time::Instant::now();
                        continue;
                    }
                    Ok(None) => return,
                    Err(_) => {}
                }
                if stat_of(&abs) != before {
                    continue;
                }
                if writing && last_event.elapsed() < WRITER_QUIET_MAX {
                    continue;
                }
                break;
            }
            if out.send(Trigger::File).await.is_err() {
                return;
            }
        }
    });
    Ok(FileWatcher {
        _watcher: watcher,
        _task: task,
    })
}

/// A validated reload, ready to send: new controllers built off-RT (where their memory is
/// allocated) for the fingers whose controller keys changed, and the diff for the report.
#[derive(Debug)]
pub struct ReloadPlan {
    /// The new configuration (becomes the running one once applied), remembering the new
    /// file's keys for the next reload.
    pub config: crate::config::CheckedConfig,
    /// What changed.
    pub diff: crate::config::ConfigDiff,
    /// One per finger to retune: the finger, how (bumpless retune or clean restart) and the
    /// controller built for the running period.
    pub retunes: Vec<PlannedRetune>,
}

/// One finger's new controller in a [`ReloadPlan`].
#[derive(Debug)]
pub struct PlannedRetune {
    /// Whose.
    pub finger: crate::protocol::FingerId,
    /// Bumpless (history kept) or Restart (kind/orders/method changed), as
    /// `ControllerParams::change_kind` decides.
    pub change: crate::config::ChangeKind,
    /// The changed controller keys (full paths).
    pub keys: Vec<String>,
    /// Built for the *running* period: a period change needs a restart, so the engine's period
    /// is what the controller must match (`Finger::swap_controller` refuses another).
    pub controller: Box<crate::control::Controller>,
}

/// Why a reload was rejected; the running parameters stay.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// The file failed to read, parse or validate (the message names the key).
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// Keys of the running file are missing from the new one. An absent key takes its built-in
    /// default, so a half-written file would silently reset them: refused, naming them.
    #[error(
        "{origin}: refused: {} of the running file's keys are missing from it: {}{} (an absent \
         key would fall back to its built-in default; write each one with the value you want, \
         the documented default included, or restart tpgd to start from the file as it is)",
        keys.len(),
        keys.iter().take(VANISHED_SHOWN).cloned().collect::<Vec<_>>().join(", "),
        if keys.len() > VANISHED_SHOWN { format!(" and {} more", keys.len() - VANISHED_SHOWN) } else { String::new() }
    )]
    Vanished {
        /// The new file.
        origin: String,
        /// The missing keys (full paths, sorted).
        keys: Vec<String>,
    },
    /// A controller could not be built for the running period.
    #[error("finger[{finger}].controller: {message}")]
    Controller {
        /// Finger index.
        finger: usize,
        /// Why.
        message: String,
    },
}

/// How many missing keys a [`PlanError::Vanished`] message lists by name.
pub const VANISHED_SHOWN: usize = 12;

/// Parse → validate → diff → build: everything a reload does before touching the RT thread.
/// `running` is the configuration in force; `text` the new file's content, `origin` its name.
pub fn plan(
    running: &crate::config::CheckedConfig,
    text: &str,
    origin: &str,
) -> Result<ReloadPlan, PlanError> {
    plan_with(running, text, origin, |_| {})
}

/// [`plan`] with `overrides` applied to the parsed file before it is checked (the daemon's
/// command-line overrides: `--sim`, `--socket`, `--rt-priority`, `--rt-cpu`), so a reload does
/// not report them as changed keys.
///
/// [`ReloadPlan::config`] is the configuration that runs *after* the reload: the new file's
/// live keys (controllers, gripper, reload, service telemetry keys) over the running
/// configuration's restart-only ones (rt, engine, link, api, sim, queue capacities, each
/// finger's calibration/limits/safe output), so that the running configuration always says what
/// actually runs and a later reload still reports a pending restart key.
pub fn plan_with(
    running: &crate::config::CheckedConfig,
    text: &str,
    origin: &str,
    overrides: impl FnOnce(&mut crate::config::Config),
) -> Result<ReloadPlan, PlanError> {
    let (mut parsed, table) = crate::config::Config::parse_with_table(text, origin)?;
    if let Some(old) = running.file() {
        let keys = crate::config::vanished_keys(old, &table);
        if !keys.is_empty() {
            return Err(PlanError::Vanished {
                origin: origin.to_string(),
                keys,
            });
        }
    }
    overrides(&mut parsed);
    let file = parsed.check(origin)?;
    plan_checked(running, file, Some(table), origin)
}

/// An edit of the running configuration planned as a reload is (the live view's
/// `setParameters`): `edit` applied to a copy of the running configuration, the result checked
/// whole (a value out of range is refused naming its key path, as in a file), diffed and the
/// changed controllers built. The running file's key set stays the reference of the next file
/// reload, which therefore sets the file's values back.
pub fn plan_edit(
    running: &crate::config::CheckedConfig,
    origin: &str,
    edit: impl FnOnce(&mut crate::config::Config),
) -> Result<ReloadPlan, PlanError> {
    let mut new = (**running).clone();
    edit(&mut new);
    let checked = new.check(origin)?;
    plan_checked(running, checked, running.file().cloned(), origin)
}

/// Diff and build for a checked new configuration (`table`: the key set the next reload
/// compares with).
fn plan_checked(
    running: &crate::config::CheckedConfig,
    file: crate::config::CheckedConfig,
    table: Option<toml::Table>,
    origin: &str,
) -> Result<ReloadPlan, PlanError> {
    let diff = crate::config::diff(running, &file);
    let config = live_part(running, file.into_inner()).check(origin)?;
    let config = match table {
        Some(t) => config.with_file(t),
        None => config,
    };
    let period_s = running.period_s();
    let mut retunes = Vec::new();
    for (finger, change) in diff.retunes() {
        let params = &config.finger(finger).controller;
        let controller = crate::control::Controller::new(params, period_s).map_err(|e| {
            PlanError::Controller {
                finger: finger.index(),
                message: e.to_string(),
            }
        })?;
        retunes.push(PlannedRetune {
            finger,
            change,
            keys: diff.fingers[finger.index()].controller_keys.clone(),
            controller: Box::new(controller),
        });
    }
    Ok(ReloadPlan {
        config,
        diff,
        retunes,
    })
}

/// The new configuration's live keys over the running one's restart-only keys (see
/// [`plan_with`]).
fn live_part(running: &crate::config::Config, new: crate::config::Config) -> crate::config::Config {
    let mut out = running.clone();
    out.gripper = new.gripper;
    out.reload = new.reload;
    out.telemetry.drain_period_ms = new.telemetry.drain_period_ms;
    out.telemetry.status_period_ms = new.telemetry.status_period_ms;
    out.telemetry.record_dir = new.telemetry.record_dir;
    for (o, n) in out.finger.iter_mut().zip(new.finger) {
        o.controller = n.controller;
    }
    out
}

#[cfg(test)]
mod plan_tests {
    use super::*;
    use crate::config::{ChangeKind, CheckedConfig};

    fn default_text() -> &'static str {
        crate::config::DEFAULT_CONFIG_TOML
    }

    fn running() -> CheckedConfig {
        crate::config::Config::load_str(default_text(), "running").unwrap()
    }

    /// The default text with the first occurrence of `from` (after the `nth` `[[finger]]`)
    /// replaced by `to`.
    fn edit(finger: usize, from: &str, to: &str) -> String {
        let t = default_text();
        let start = t.match_indices("\n[[finger]]\n").nth(finger).unwrap().0;
        let at = start + t[start..].find(&format!("\n{from}")).unwrap() + 1;
        format!("{}{}{}", &t[..at], to, &t[at + from.len()..])
    }

    #[test]
    fn a_gain_change_plans_one_bumpless_retune() {
        let p = plan(&running(), &edit(1, "kp = 0.001", "kp = 1.7"), "new").unwrap();
        assert_eq!(p.retunes.len(), 1);
        let r = &p.retunes[0];
        assert_eq!(r.finger.index(), 1);
        assert_eq!(r.change, ChangeKind::Bumpless);
        assert!(r.keys.iter().any(|k| k.ends_with("kp")), "{:?}", r.keys);
        assert!(p.diff.needs_restart.is_empty());
        assert_eq!(r.controller.params().fopid.kp, 1.7);
    }

    #[test]
    fn an_order_change_plans_a_restart_and_restart_keys_are_reported() {
        let text =
            edit(0, "lambda = 1.0", "lambda = 0.8").replace("period_us = 1000", "period_us = 2000");
        let p = plan(&running(), &text, "new").unwrap();
        assert_eq!(p.retunes.len(), 1);
        assert_eq!(p.retunes[0].change, ChangeKind::Restart);
        assert_eq!(p.diff.needs_restart, vec!["rt.period_us".to_string()]);
        // The restart key keeps its running value; the controller change is live.
        assert_eq!(p.config.rt.period_us, 1000);
        assert_eq!(
            p.config.finger[0].controller,
            p.retunes[0].controller.params().clone()
        );
        // Built for the running period, not the new one.
        assert_eq!(p.retunes[0].controller.period_s(), 1e-3);
    }

    #[test]
    fn an_invalid_file_is_rejected_naming_the_key() {
        let e = plan(&running(), &edit(2, "lambda = 1.0", "lambda = 9.0"), "new").unwrap_err();
        assert!(e.to_string().contains("lambda"), "{e}");
        let e = plan(&running(), "not = [toml", "new").unwrap_err();
        assert!(e.to_string().contains("new"), "{e}");
    }

    #[test]
    fn a_file_cut_after_the_third_finger_header_is_refused_naming_the_vanished_keys() {
        let t = default_text();
        let header = "\n[[finger]]\n";
        let third = t.match_indices(header).nth(2).unwrap().0;
        let cut = &t[..third + header.len()];
        // On its own the cut file is valid: finger 2 would run the built-in defaults.
        crate::config::Config::load_str(cut, "cut").unwrap();
        let e = plan(&running(), cut, "/etc/tpgd/tpgd.toml").unwrap_err();
        let PlanError::Vanished { keys, .. } = &e else {
            panic!("not refused for vanished keys: {e}");
        };
        for k in [
            "finger[2].valve_sign",
            "finger[2].controller.fopid.kp",
            "finger[2].limits.feedback_timeout_ms",
            "sim.seed",
        ] {
            assert!(keys.iter().any(|v| v == k), "{k} not in {keys:?}");
        }
        assert!(
            !keys
                .iter()
                .any(|k| k.starts_with("finger[0]") || k.starts_with("finger[1]")),
            "{keys:?}"
        );
        let msg = e.to_string();
        assert!(msg.starts_with("/etc/tpgd/tpgd.toml: refused"), "{msg}");
        assert!(msg.contains("finger[2]."), "{msg}");
        assert!(msg.contains(" more "), "a long list is cut short: {msg}");
    }

    #[test]
    fn a_removed_key_is_refused_and_an_explicit_default_is_the_way_to_ask_for_it() {
        let removed = edit(1, "kp = 0.001", "");
        let e = plan(&running(), &removed, "new").unwrap_err();
        assert!(
            e.to_string().contains(
                "1 of the running file's keys are missing from it: finger[1].controller.fopid.kp"
            ),
            "{e}"
        );
        // The built-in default (3.0) written out: a plain retune.
        let explicit = edit(1, "kp = 0.001", "kp = 3.0");
        let p = plan(&running(), &explicit, "new").unwrap();
        assert_eq!(p.retunes.len(), 1);
        assert_eq!(p.retunes[0].controller.params().fopid.kp, 3.0);
        // The applied plan remembers the new file: its keys are the next reload's reference.
        let next = plan(&p.config, &explicit, "new").unwrap();
        assert!(next.diff.is_empty());
        // A running configuration built in code has no file to compare with.
        let code = running().into_inner().check("code").unwrap();
        plan(&code, &removed, "new").unwrap();
    }

    #[test]
    fn another_method_or_link_kind_is_a_change_not_a_dropped_key() {
        let text = edit(
            0,
            "gl = { memory = 1000 }",
            "oustaloup = { order_n = 5, omega_b_rad_s = 0.01, omega_h_rad_s = 1000.0 }",
        );
        let p = plan(&running(), &text, "new").unwrap();
        assert_eq!(p.retunes.len(), 1);
        assert_eq!(p.retunes[0].change, ChangeKind::Restart);
        // Serial → sim with the serial keys gone: reported as needing a restart, not refused.
        let t = default_text();
        let at = t.find("[link]\n").unwrap();
        let end = t[at..].find("\n[api]").unwrap() + at;
        let sim = format!("{}[link]\nkind = \"sim\"\n{}", &t[..at], &t[end..]);
        let p = plan(&running(), &sim, "new").unwrap();
        assert!(
            p.diff.needs_restart.iter().any(|k| k.starts_with("link")),
            "{:?}",
            p.diff
        );
    }

    #[test]
    fn an_edit_of_the_running_configuration_plans_like_a_file() {
        let run = running();
        let p = plan_edit(&run, "live view", |c| c.finger[0].controller.fopid.kp = 0.5).unwrap();
        assert_eq!(p.retunes.len(), 1);
        assert_eq!(p.retunes[0].finger.index(), 0);
        assert_eq!(p.retunes[0].change, ChangeKind::Bumpless);
        assert_eq!(
            p.retunes[0].keys,
            vec!["finger[0].controller.fopid.kp".to_string()]
        );
        assert_eq!(p.config.finger[0].controller.fopid.kp, 0.5);
        // The running file stays the reference: reloading it is a change back.
        assert_eq!(p.config.file(), run.file());
        let back = plan(&p.config, default_text(), "file").unwrap();
        assert_eq!(back.retunes.len(), 1);
        // Out of range: refused with the key path and the origin, nothing planned.
        let e = plan_edit(&run, "live view", |c| {
            c.finger[1].controller.fopid.lambda = 9.0
        })
        .unwrap_err();
        assert!(
            e.to_string().starts_with(
                "live view: finger[1].controller.fopid.lambda = 9 is not allowed: expected an \
                 integral order in (0, 1]"
            ),
            "{e}"
        );
    }

    #[test]
    fn no_change_plans_nothing() {
        let p = plan(&running(), default_text(), "same").unwrap();
        assert!(p.retunes.is_empty() && p.diff.is_empty());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "current_thread")]
    async fn a_burst_of_writes_and_a_rename_give_one_trigger() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("tpgd.toml");
        std::fs::write(&cfg, "a = 1\n").unwrap();
        let (tx, mut rx) = mpsc::channel(4);
        let _w = watch_file(&cfg, Duration::from_millis(150), tx).unwrap();
        // Another file in the directory does not count.
        std::fs::write(dir.path().join("other.toml"), "x").unwrap();
        let none = tokio::time::timeout(Duration::from_millis(400), rx.recv()).await;
        assert!(none.is_err(), "an unrelated file triggered a reload");
        // A save: several writes, then an editor-style rename over the file.
        for i in 0..5 {
            std::fs::write(&cfg, format!("a = {i}\n")).unwrap();
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let tmp = dir.path().join(".tpgd.toml.swp");
        std::fs::write(&tmp, "a = 9\n").unwrap();
        std::fs::rename(&tmp, &cfg).unwrap();
        let got = tokio::time::timeout(Duration::from_secs(3), rx.recv()).await;
        assert_eq!(got.unwrap(), Some(Trigger::File));
        let more = tokio::time::timeout(Duration::from_millis(400), rx.recv()).await;
        assert!(more.is_err(), "one save gave more than one trigger");
        // The watch survives the rename.
        std::fs::write(&cfg, "a = 10\n").unwrap();
        let again = tokio::time::timeout(Duration::from_secs(3), rx.recv()).await;
        assert_eq!(again.unwrap(), Some(Trigger::File));
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_writer_pausing_between_chunks_is_waited_for() {
        use std::io::Write;
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("tpgd.toml");
        std::fs::write(&cfg, "a = 1\n").unwrap();
        let (tx, mut rx) = mpsc::channel(4);
        let debounce = Duration::from_millis(100);
        let _w = watch_file(&cfg, debounce, tx).unwrap();
        // A writer rewriting the file in chunks with pauses longer than the debounce time.
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .truncate(true)
            .open(&cfg)
            .unwrap();
        for chunk in ["[rt]\n", "period_us = 1000\n", "[engine]\n"] {
            f.write_all(chunk.as_bytes()).unwrap();
            let early = tokio::time::timeout(debounce * 4, rx.recv()).await;
            assert!(
                early.is_err(),
                "reloaded while the writer still had the file open"
            );
        }
        drop(f);
        let got = tokio::time::timeout(Duration::from_secs(3), rx.recv()).await;
        assert_eq!(
            got.unwrap(),
            Some(Trigger::File),
            "no reload after the close"
        );
        let more = tokio::time::timeout(debounce * 4, rx.recv()).await;
        assert!(more.is_err(), "one rewrite gave more than one trigger");
    }

    #[test]
    fn a_path_without_a_file_name_is_refused() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let (tx, _rx) = mpsc::channel(1);
        let e = rt
            .block_on(async { watch_file(Path::new("/"), Duration::from_millis(10), tx) })
            .unwrap_err();
        assert!(e.to_string().contains("reload.watch_file"), "{e}");
    }
}
