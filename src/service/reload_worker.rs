//! The reload worker: applies SIGHUP / API / file-change reloads to the running daemon.
//!
//! Reloads run one at a time on one task: read → [`reload::plan_with`] (parse, validate, diff,
//! controllers built here, off-RT) → one `Retune` per changed finger, each acknowledged with the
//! swap cycle → the running configuration replaced. A live-view `setParameters` is the same job
//! with an edit of the running configuration instead of the file ([`reload::plan_edit`]), so it
//! is validated, swapped bumplessly, acknowledged, counted and reported exactly as a reload. systemd hears `RELOADING=1` before and
//! `READY=1` after. A rejected file changes nothing; either way the outcome is in the log and in
//! `status.last_reload`.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};

use super::api::{ApiError, ReloadReport, RetuneReport};
use super::handles::{ServiceHandles, ACK_TIMEOUT};
use super::reload::{self, Trigger};
use crate::config::Overrides;
use crate::rt::channels::{EngineCommand, EngineEvent};

/// How long the reload worker waits for the config file's content (it reads only regular
/// files, non-blocking, so this bounds only a hung filesystem such as a dead NFS server).
pub const RELOAD_READ_TIMEOUT: Duration = Duration::from_secs(5);

pub(crate) use super::handles::{ConfigEdit, ReloadJob};

/// Where a live-view parameter change says it came from (the origin in its error messages).
pub const PARAMETERS_ORIGIN: &str = "live view setParameters";

/// Applies `edit` to the running configuration as a reload of a file with that change would be:
/// validated whole, the changed controllers built off-RT and swapped bumplessly (or restarted,
/// as the change requires), each swap acknowledged by the RT loop, counted and kept in
/// `status.last_reload`. A refused edit changes nothing.
pub(crate) async fn reload_edit(
    h: &ServiceHandles,
    trigger: Trigger,
    edit: ConfigEdit,
    timeout: Duration,
) -> Result<ReloadReport, super::api::ApiError> {
    request(&h.reload_jobs, trigger, Some(edit), timeout).await
}

/// Queues `job` (its `reply` is set here) and waits at most `timeout` for the worker's report.
pub(crate) async fn request(
    jobs: &mpsc::Sender<ReloadJob>,
    trigger: Trigger,
    edit: Option<ConfigEdit>,
    timeout: Duration,
) -> Result<ReloadReport, ApiError> {
    use super::api::ErrorKind;
    let (tx, rx) = oneshot::channel();
    let job = ReloadJob {
        trigger,
        reply: Some(tx),
        edit,
    };
    jobs.try_send(job).map_err(|_| {
        ApiError::new(
            ErrorKind::Busy,
            "reload: the queue of reloads is full; try again",
        )
    })?;
    match tokio::time::timeout(timeout, rx).await {
        Ok(Ok(report)) => Ok(report),
        Ok(Err(_)) => Err(ApiError::new(
            ErrorKind::ShuttingDown,
            "the daemon is shutting down",
        )),
        Err(_) => Err(ApiError::new(
            ErrorKind::Busy,
            format!(
                "reload: timed out after {} s waiting for the reload worker; the reload may \
                 still complete: see status.last_reload",
                timeout.as_secs()
            ),
        )),
    }
}

fn unix_now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn rejected(trigger: Trigger, error: String) -> ReloadReport {
    ReloadReport {
        trigger: trigger.name().to_string(),
        applied: false,
        error: Some(error),
        retunes: Vec::new(),
        needs_restart: Vec::new(),
        service_keys: Vec::new(),
        unix_time_s: unix_now_s(),
    }
}

/// One parameter edit (the live view): planned on the running configuration and applied as a
/// reload is.
async fn edit_once(h: &ServiceHandles, trigger: Trigger, edit: ConfigEdit) -> ReloadReport {
    let running = h.config_snapshot();
    match reload::plan_edit(&running, PARAMETERS_ORIGIN, edit) {
        Ok(plan) => apply(h, trigger, running, plan, PARAMETERS_ORIGIN).await,
        Err(e) => rejected(trigger, e.to_string()),
    }
}

/// One reload, start to finish (module doc).
async fn reload_once(h: &ServiceHandles, trigger: Trigger, overrides: &Overrides) -> ReloadReport {
    let Some(path) = h.config_path.clone() else {
        return rejected(
            trigger,
            "the daemon runs the embedded default (no --config): nothing to reload".into(),
        );
    };
    // Only a regular file, at most MAX_CONFIG_BYTES (config::read_text), and never waited for
    // longer than RELOAD_READ_TIMEOUT: a reload worker stuck on a read would stall every reload.
    let p = path.clone();
    let read = tokio::task::spawn_blocking(move || crate::config::read_text(&p));
    let text = match tokio::time::timeout(RELOAD_READ_TIMEOUT, read).await {
        Ok(Ok(Ok(t))) => t,
        Ok(Ok(Err(e))) => return rejected(trigger, e.to_string()),
        Ok(Err(e)) => return rejected(trigger, format!("{}: reading: {e}", path.display())),
        Err(_) => {
            return rejected(
                trigger,
                format!(
                    "{}: reading did not finish within {} s",
                    path.display(),
                    RELOAD_READ_TIMEOUT.as_secs()
                ),
            )
        }
    };
    let running = h.config_snapshot();
    let origin = path.display().to_string();
    let plan = match reload::plan_with(&running, &text, &origin, |c| overrides.apply(c)) {
        Ok(p) => p,
        Err(e) => return rejected(trigger, e.to_string()),
    };
    apply(h, trigger, running, plan, &origin).await
}

/// Sends a plan's retunes (each acknowledged by the RT loop) and makes its configuration the
/// running one; a finger whose retune failed keeps its running controller, in the loop and in
/// the running configuration alike.
async fn apply(
    h: &ServiceHandles,
    trigger: Trigger,
    running: crate::config::CheckedConfig,
    plan: reload::ReloadPlan,
    origin: &str,
) -> ReloadReport {
    let mut config = plan.config.clone().into_inner();
    let mut retunes = Vec::new();
    let mut errors = Vec::new();
    for r in plan.retunes {
        let i = r.finger.index();
        let cmd = EngineCommand::Retune {
            finger: r.finger,
            controller: r.controller,
        };
        let failure = match h.submit_and_wait(cmd, ACK_TIMEOUT).await {
            Ok(EngineEvent::Retuned {
                cycle, bumpless, ..
            }) => {
                retunes.push(RetuneReport {
                    finger: i,
                    cycle,
                    bumpless,
                    keys: r.keys,
                });
                None
            }
            Ok(other) => Some(format!(
                "finger[{i}]: the RT loop refused the retune: {other:?}"
            )),
            Err(e) => Some(format!("finger[{i}]: {}", ApiError::from(e).message)),
        };
        if let Some(f) = failure {
            errors.push(f);
            // The finger kept its running controller: so does the running configuration.
            if let (Some(c), Some(old)) = (config.finger.get_mut(i), running.finger.get(i)) {
                c.controller = old.controller.clone();
            }
        }
    }
    let applied_any = !retunes.is_empty();
    // The new file's keys become the running file's: the next reload compares with them.
    let file = plan.config.file().cloned();
    match config.check(origin).map(|c| match file {
        Some(t) => c.with_file(t),
        None => c,
    }) {
        Ok(c) => match h.config.write() {
            Ok(mut w) => *w = c,
            Err(p) => *p.into_inner() = c,
        },
        Err(e) => errors.push(format!("running configuration not updated: {e}")),
    }
    ReloadReport {
        trigger: trigger.name().to_string(),
        applied: errors.is_empty() || applied_any,
        error: (!errors.is_empty()).then(|| errors.join("; ")),
        retunes,
        needs_restart: plan.diff.needs_restart,
        service_keys: plan.diff.service,
        unix_time_s: unix_now_s(),
    }
}

/// Longest reload error quoted in systemd's STATUS= (the whole one is in the log and in
/// `status.last_reload`).
const STATUS_ERROR_CHARS: usize = 160;

/// The reload's outcome as the end of systemd's STATUS= line: `reload (sighup) applied: 1
/// retune`, `reload (api) REJECTED: <error>`.
fn outcome_line(r: &ReloadReport) -> String {
    let short = |e: &str| {
        if e.chars().count() > STATUS_ERROR_CHARS {
            let cut: String = e.chars().take(STATUS_ERROR_CHARS).collect();
            format!("{cut}…")
        } else {
            e.to_string()
        }
    };
    let mut out = match (r.applied, r.error.as_deref()) {
        (false, e) => format!(
            "reload ({}) REJECTED: {}",
            r.trigger,
            short(e.unwrap_or("?"))
        ),
        (true, Some(e)) => format!("reload ({}) partly applied: {}", r.trigger, short(e)),
        (true, None) => format!(
            "reload ({}) applied: {} retune{}",
            r.trigger,
            r.retunes.len(),
            if r.retunes.len() == 1 { "" } else { "s" }
        ),
    };
    if r.applied && !r.needs_restart.is_empty() {
        out.push_str(&format!(", restart pending: {}", r.needs_restart.join(" ")));
    }
    out
}

fn log_reload(r: &ReloadReport) {
    if !r.applied {
        tracing::warn!(
            trigger = %r.trigger,
            error = r.error.as_deref().unwrap_or(""),
            "reload rejected: the running parameters are unchanged"
        );
        return;
    }
    for t in &r.retunes {
        tracing::info!(
            trigger = %r.trigger,
            finger = t.finger,
            cycle = t.cycle,
            bumpless = t.bumpless,
            keys = ?t.keys,
            "reload: controller swapped"
        );
    }
    if !r.needs_restart.is_empty() {
        tracing::warn!(keys = ?r.needs_restart, "reload: these keys take effect only after a restart");
    }
    if let Some(e) = &r.error {
        tracing::warn!(error = %e, "reload: partly applied");
    }
    tracing::info!(
        trigger = %r.trigger,
        retunes = r.retunes.len(),
        service_keys = ?r.service_keys,
        "reload applied"
    );
}

/// Starts or stops the file watcher to match `reload.watch_file`.
fn sync_watcher(
    h: &ServiceHandles,
    watcher: &mut Option<reload::FileWatcher>,
    triggers: &mpsc::Sender<Trigger>,
) {
    let cfg = h.config_snapshot();
    match (&h.config_path, cfg.reload.watch_file, watcher.is_some()) {
        (Some(path), true, false) => {
            let debounce = Duration::from_millis(u64::from(cfg.reload.debounce_ms));
            match reload::watch_file(path, debounce, triggers.clone()) {
                Ok(w) => {
                    tracing::info!(path = %path.display(), "reload: watching the config file");
                    *watcher = Some(w);
                }
                Err(e) => tracing::error!("{e}; reload on file change is off"),
            }
        }
        (_, false, true) => {
            tracing::info!("reload: no longer watching the config file");
            *watcher = None;
        }
        (None, true, _) => {
            tracing::warn!("reload.watch_file: no --config file to watch");
        }
        _ => {}
    }
}

/// The reload worker: takes reload jobs (API requests), file-watcher triggers and SIGHUPs one at
/// a time and runs each to the end (module doc); every outcome is logged and kept in `last`.
pub(super) async fn reload_worker(
    h: ServiceHandles,
    mut jobs: mpsc::Receiver<ReloadJob>,
    last: Arc<Mutex<Option<ReloadReport>>>,
    overrides: Overrides,
) {
    let (trig_tx, mut trig_rx) = mpsc::channel::<Trigger>(4);
    let mut watcher = None;
    sync_watcher(&h, &mut watcher, &trig_tx);
    let mut sighup = h.reload_requests();
    loop {
        let job = tokio::select! {
            j = jobs.recv() => match j { Some(j) => j, None => return },
            t = trig_rx.recv() => match t {
                Some(trigger) => ReloadJob { trigger, reply: None, edit: None },
                None => continue,
            },
            s = sighup.recv() => match s {
                Ok(()) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                    ReloadJob { trigger: Trigger::Sighup, reply: None, edit: None }
                }
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
            },
            _ = h.shutting_down() => return,
        };
        let _ = h.notifier.reloading();
        let report = match job.edit {
            Some(edit) => edit_once(&h, job.trigger, edit).await,
            None => reload_once(&h, job.trigger, &overrides).await,
        };
        let _ = h.notifier.ready();
        log_reload(&report);
        h.reloads.count(report.applied, report.error.is_some());
        h.set_reload_outcome(outcome_line(&report));
        *last.lock().unwrap_or_else(|p| p.into_inner()) = Some(report.clone());
        sync_watcher(&h, &mut watcher, &trig_tx);
        if let Some(tx) = job.reply {
            let _ = tx.send(report);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_status_line_names_the_reload_outcome_and_cuts_long_errors() {
        let mut r = rejected(Trigger::Sighup, "x".repeat(500));
        let line = outcome_line(&r);
        assert!(line.starts_with("reload (sighup) REJECTED: xxx"), "{line}");
        assert_eq!(
            line.chars().count(),
            "reload (sighup) REJECTED: ".len() + 160 + 1
        );
        r.applied = true;
        r.error = None;
        r.retunes = vec![RetuneReport {
            finger: 1,
            cycle: 9,
            bumpless: true,
            keys: vec![],
        }];
        r.needs_restart = vec!["api.max_clients".into()];
        assert_eq!(
            outcome_line(&r),
            "reload (sighup) applied: 1 retune, restart pending: api.max_clients"
        );
    }
}
