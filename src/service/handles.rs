//! [`ServiceHandles`]: what every task on the service runtime gets (the daemon's extension
//! points for the operator side, issue 6), and the acknowledgement bookkeeping behind
//! [`ServiceHandles::submit_and_wait`] and [`ServiceHandles::stats`].

use std::collections::HashMap;
use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::Duration;

use tokio::sync::{broadcast, mpsc, oneshot, watch};

use crate::config::CheckedConfig;
use crate::rt::channels::{
    CycleSample, EngineCommand, EngineEvent, EngineStatus, RequestId, ServiceEnd, SubmitError,
};
use crate::rt::setup::RtSetupReport;
use crate::rt::stats::RtStats;
use crate::service::api::{ApiError, ErrorKind, ReloadReport};
use crate::service::reload::Trigger;
use crate::service::systemd::Notifier;

/// An edit of the running configuration (the live view's parameters).
pub(crate) type ConfigEdit = Box<dyn FnOnce(&mut crate::config::Config) + Send>;

/// A reload request for the worker; `reply` gets the outcome (API requests wait for it).
pub(crate) struct ReloadJob {
    pub(crate) trigger: Trigger,
    pub(crate) reply: Option<oneshot::Sender<ReloadReport>>,
    /// `None`: reload the config file; `Some`: apply this edit to the running configuration.
    pub(crate) edit: Option<ConfigEdit>,
}

impl std::fmt::Debug for ReloadJob {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReloadJob")
            .field("trigger", &self.trigger)
            .field("edit", &self.edit.is_some())
            .finish()
    }
}

/// A request's acknowledgement (the engine's Applied / Retuned / Rejected event) could not be
/// had.
#[derive(Debug, thiserror::Error)]
pub enum AckError {
    /// The command queue refused it.
    #[error(transparent)]
    Submit(#[from] SubmitError),
    /// No acknowledgement within the timeout.
    #[error("no acknowledgement from the RT loop within {0:?}")]
    Timeout(Duration),
    /// The daemon is shutting down.
    #[error("the daemon is shutting down")]
    ShuttingDown,
}

/// Reload jobs queued at most (API reloads and live-view parameter changes); more are refused
/// as busy.
const RELOAD_QUEUE: usize = 4;

/// How long a command waits for the RT thread's acknowledgement (a healthy loop answers within
/// one period; the slack covers a loaded machine).
pub const ACK_TIMEOUT: Duration = Duration::from_secs(2);

impl From<AckError> for ApiError {
    fn from(e: AckError) -> Self {
        match e {
            AckError::Submit(s) => ApiError::new(
                ErrorKind::Busy,
                format!("the RT command queue is full, try again: {s}"),
            ),
            AckError::Timeout(t) => ApiError::new(
                ErrorKind::Busy,
                format!("the RT loop did not acknowledge within {t:?}"),
            ),
            AckError::ShuttingDown => {
                ApiError::new(ErrorKind::ShuttingDown, "the daemon is shutting down")
            }
        }
    }
}

/// Requests waiting for an answer of type `T`, by id.
pub(crate) type PendingMap<T> = HashMap<RequestId, oneshot::Sender<T>>;
pub(crate) type AckMap = PendingMap<EngineEvent>;
pub(crate) type StatsMap = PendingMap<(u64, Box<RtStats>)>;
/// One of [`ServiceHandles::lock_acks`] / [`ServiceHandles::lock_stats`].
type LockPending<T> = for<'a> fn(&'a ServiceHandles) -> MutexGuard<'a, PendingMap<T>>;

/// Requests waiting for their acknowledgement.
#[derive(Debug, Default)]
pub(crate) struct Pending {
    acks: Mutex<AckMap>,
    stats: Mutex<StatsMap>,
}

/// Reloads by outcome since start (the metrics endpoint's `tpgd_reloads_total`).
#[derive(Debug, Default)]
pub struct ReloadCounts {
    applied: AtomicU64,
    partly_applied: AtomicU64,
    rejected: AtomicU64,
}

impl ReloadCounts {
    /// Counts one reload: `applied` without `error` is applied, with one partly applied (some
    /// retunes went through), not `applied` is rejected.
    pub fn count(&self, applied: bool, error: bool) {
        let c = match (applied, error) {
            (false, _) => &self.rejected,
            (true, true) => &self.partly_applied,
            (true, false) => &self.applied,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    /// (applied, partly applied, rejected).
    pub fn get(&self) -> (u64, u64, u64) {
        (
            self.applied.load(Ordering::Relaxed),
            self.partly_applied.load(Ordering::Relaxed),
            self.rejected.load(Ordering::Relaxed),
        )
    }
}

/// What every service task gets (module doc, "Extension points").
#[derive(Debug, Clone)]
pub struct ServiceHandles {
    /// The engine's service end. Its receivers are drained by the daemon (subscribe instead);
    /// its `commands` sender and `shared` state are for everyone.
    pub engine: ServiceEnd,
    /// The running configuration (a reload replaces it after the engine applied the change).
    pub config: Arc<RwLock<CheckedConfig>>,
    /// The file the configuration came from (`None`: embedded).
    pub config_path: Option<PathBuf>,
    /// systemd notification.
    pub notifier: Arc<Notifier>,
    /// The RT set-up report.
    pub rt_report: Arc<RtSetupReport>,
    /// Reloads by outcome (counted by the reload worker).
    pub reloads: Arc<ReloadCounts>,
    pub(crate) samples: broadcast::Sender<Arc<Vec<CycleSample>>>,
    pub(crate) events: broadcast::Sender<EngineEvent>,
    pub(crate) reload: broadcast::Sender<()>,
    pub(crate) shutdown_tx: Arc<watch::Sender<bool>>,
    pub(crate) shutdown_rx: watch::Receiver<bool>,
    pub(crate) pending: Arc<Pending>,
    pub(crate) failure: Arc<Mutex<Option<String>>>,
    pub(crate) reload_outcome: Arc<Mutex<Option<String>>>,
    pub(crate) status_now: Arc<tokio::sync::Notify>,
    /// The reload worker's job queue (the API task starts the worker with the receiver).
    pub(crate) reload_jobs: mpsc::Sender<ReloadJob>,
    pub(crate) reload_jobs_rx: Arc<Mutex<Option<mpsc::Receiver<ReloadJob>>>>,
}

impl ServiceHandles {
    /// The handles for a running engine (the daemon builds them once).
    pub(crate) fn new(
        engine: ServiceEnd,
        config: CheckedConfig,
        config_path: Option<PathBuf>,
        notifier: Arc<Notifier>,
        rt_report: RtSetupReport,
    ) -> Self {
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let (reload_jobs, jobs_rx) = mpsc::channel(RELOAD_QUEUE);
        Self {
            engine,
            config: Arc::new(RwLock::new(config)),
            config_path,
            notifier,
            rt_report: Arc::new(rt_report),
            reloads: Arc::new(ReloadCounts::default()),
            samples: broadcast::channel(256).0,
            events: broadcast::channel(4096).0,
            reload: broadcast::channel(16).0,
            shutdown_tx: Arc::new(shutdown_tx),
            shutdown_rx,
            pending: Arc::new(Pending::default()),
            failure: Arc::new(Mutex::new(None)),
            reload_outcome: Arc::new(Mutex::new(None)),
            status_now: Arc::new(tokio::sync::Notify::new()),
            reload_jobs,
            reload_jobs_rx: Arc::new(Mutex::new(Some(jobs_rx))),
        }
    }

    /// The reload worker's job queue receiver, once (the API task, which starts the worker).
    pub(crate) fn take_reload_jobs(&self) -> Option<mpsc::Receiver<ReloadJob>> {
        self.reload_jobs_rx
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
    }

    /// Queues a request without waiting.
    pub fn submit(&self, cmd: EngineCommand) -> Result<RequestId, SubmitError> {
        self.engine.submit(cmd)
    }

    /// Queues a request and waits for the engine's Applied / Retuned / Rejected event. The
    /// engine applies it only within the first half of `timeout` (after that it answers
    /// `Rejected { reason: Expired }`), so a timed-out request never runs later.
    pub async fn submit_and_wait(
        &self,
        cmd: EngineCommand,
        timeout: Duration,
    ) -> Result<EngineEvent, AckError> {
        self.request(Self::lock_acks, cmd, timeout).await
    }

    /// A copy of the RT statistics (histograms and counters) and the cycle it was taken at. The
    /// buffer is allocated here, off-RT.
    pub async fn stats(&self, timeout: Duration) -> Result<(u64, Box<RtStats>), AckError> {
        let max_us = self.config_snapshot().rt.histogram_max_us;
        let buffer = match RtStats::new(max_us) {
            Ok(b) => Box::new(b),
            Err(_) => return Err(AckError::Timeout(Duration::ZERO)),
        };
        self.request(Self::lock_stats, EngineCommand::Stats { buffer }, timeout)
            .await
    }

    /// Registers a fresh id in `pending` (before the RT loop can answer), queues `command`
    /// under it and waits for the answer the service loop routes there; the entry is removed
    /// again if the queue refuses the request or the wait times out.
    async fn request<T>(
        &self,
        pending: LockPending<T>,
        command: EngineCommand,
        timeout: Duration,
    ) -> Result<T, AckError> {
        let (tx, rx) = oneshot::channel();
        let id = self.engine.next_id();
        pending(self).insert(id, tx);
        // The RT loop refuses it once half the timeout has passed (`RejectReason::Expired`), so
        // its answer still arrives before we give up: a request answered "no acknowledgement"
        // never runs later (a stalled engine would otherwise apply it whenever it resumed).
        let half = u64::try_from(timeout.as_nanos() / 2).unwrap_or(u64::MAX);
        let not_after = crate::rt::MonotonicClock::now().saturating_add(half);
        if let Err(e) = self.engine.submit_until(id, command, Some(not_after)) {
            pending(self).remove(&id);
            return Err(e.into());
        }
        match tokio::time::timeout(timeout, rx).await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(_)) => Err(AckError::ShuttingDown),
            Err(_) => {
                pending(self).remove(&id);
                Err(AckError::Timeout(timeout))
            }
        }
    }

    /// The latest status snapshot.
    pub fn status(&self) -> EngineStatus {
        self.engine.status()
    }

    /// Batches of samples as the daemon drains them (every `telemetry.drain_period_ms`). A
    /// receiver that lags more than 256 batches loses the oldest (`RecvError::Lagged`).
    pub fn subscribe_samples(&self) -> broadcast::Receiver<Arc<Vec<CycleSample>>> {
        self.samples.subscribe()
    }

    /// Every engine event.
    pub fn subscribe_events(&self) -> broadcast::Receiver<EngineEvent> {
        self.events.subscribe()
    }

    /// One message per SIGHUP (`systemctl reload`).
    pub fn reload_requests(&self) -> broadcast::Receiver<()> {
        self.reload.subscribe()
    }

    /// A copy of the running configuration.
    pub fn config_snapshot(&self) -> CheckedConfig {
        match self.config.read() {
            Ok(c) => c.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }

    /// Asks the daemon to shut down (as SIGTERM does).
    pub fn request_shutdown(&self) {
        let _ = self.shutdown_tx.send(true);
    }

    /// A task cannot go on and the daemon must not either (the operator socket cannot be
    /// bound): logs `why`, records it and shuts down; the daemon then exits non-zero with it
    /// (`DaemonError::Service`), so systemd's `Restart=on-failure` and scripts see a failure.
    /// The first failure is the one reported.
    pub fn fail(&self, why: impl Into<String>) {
        let why = why.into();
        tracing::error!("{why}; stopping");
        self.failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(why);
        self.request_shutdown();
    }

    /// The failure a task reported with [`ServiceHandles::fail`], if any.
    pub fn failure(&self) -> Option<String> {
        self.failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Records the last reload's outcome in one line (`reload (sighup) REJECTED: ...`): every
    /// systemd STATUS= from now on ends with it, and one goes out at once.
    pub fn set_reload_outcome(&self, line: String) {
        *self
            .reload_outcome
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = Some(line);
        self.status_now.notify_one();
    }

    /// The last reload's outcome line ([`ServiceHandles::set_reload_outcome`]).
    pub fn reload_outcome(&self) -> Option<String> {
        self.reload_outcome
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Resolves when shutdown has begun.
    pub async fn shutting_down(&self) {
        let mut rx = self.shutdown_rx.clone();
        let _ = rx.wait_for(|s| *s).await;
    }

    pub(crate) fn lock_acks(&self) -> MutexGuard<'_, AckMap> {
        self.pending.acks.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(crate) fn lock_stats(&self) -> MutexGuard<'_, StatsMap> {
        self.pending.stats.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A task on the service runtime: the operator API, reload, recorders, the demo.
pub type ServiceTask =
    Box<dyn FnOnce(ServiceHandles) -> Pin<Box<dyn Future<Output = ()> + Send>> + Send>;
