//! The optional Prometheus endpoint (`[metrics]`, docs/operating.md "Metrics"): `GET /metrics`
//! in the Prometheus text format 0.0.4, served by a small HTTP/1 server (hyper) on the service
//! runtime.
//!
//! Everything it shows is what the service side already has: the status snapshot (cycles,
//! overruns, fingers, link counters, queue drops), the RT statistics copy that
//! [`ServiceHandles::stats`] asks for (histograms; at most once per `metrics.stats_interval_ms`,
//! whatever the scrape rate), the engine's events (faults by reason, link problems) and the
//! reload worker's counts. The RT thread does nothing new for it.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::fmt;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper::{header, Method, Request, Response, StatusCode};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, NoLabelSet};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;
use tokio::net::TcpListener;

use crate::config::MetricsConfig;
use crate::finger::{FaultReason, FingerState};
use crate::protocol::FINGERS;
use crate::rt::channels::{EngineEvent, EngineStatus, LinkEventKind};
use crate::rt::stats::{Histogram, RtStats};
use crate::service::handles::{ServiceHandles, ServiceTask, ACK_TIMEOUT};

/// Connections served at once; more are closed at accept (a scraper needs one).
const MAX_CONNECTIONS: usize = 4;
/// A request's header must arrive within this.
const HEADER_TIMEOUT: Duration = Duration::from_secs(5);
/// A connection is closed after this, whatever it does (keep-alive scrapers reconnect).
const CONNECTION_LIFETIME: Duration = Duration::from_secs(60);

/// The `le` bounds of both histograms, µs (those below the RT histogram's bin limit are used:
/// its overflow cannot be split).
const BUCKETS_US: [u64; 14] = [
    5, 10, 20, 50, 100, 200, 300, 500, 700, 1000, 2000, 5000, 10_000, 100_000,
];

/// Every fault reason, so each counter exists (at 0) before its first fault.
const FAULT_REASONS: [FaultReason; FaultReason::ALL.len()] = FaultReason::ALL;

/// Every link problem kind.
const LINK_PROBLEMS: [&str; 5] = ["would_block", "silent", "disconnected", "io", "other"];

fn link_problem_name(k: LinkEventKind) -> &'static str {
    match k {
        LinkEventKind::WouldBlock => "would_block",
        LinkEventKind::Silent { .. } => "silent",
        LinkEventKind::Disconnected => "disconnected",
        LinkEventKind::Io { .. } => "io",
        LinkEventKind::Other => "other",
    }
}

/// What the event stream adds to the status snapshot: counts since start.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EventCounts {
    /// Faults entered, by (finger, reason name).
    pub faults: BTreeMap<(usize, &'static str), u64>,
    /// Link problems, by kind.
    pub link_problems: BTreeMap<&'static str, u64>,
    /// Link recoveries.
    pub link_recoveries: u64,
    /// Times the overrun detector latched.
    pub overrun_faults: u64,
    /// Controller swaps acknowledged.
    pub retunes: u64,
    /// Requests the RT loop refused.
    pub requests_rejected: u64,
    /// Events this endpoint did not see (its subscription lagged).
    pub events_missed: u64,
}

impl Default for EventCounts {
    fn default() -> Self {
        let mut faults = BTreeMap::new();
        for f in 0..FINGERS {
            for r in FAULT_REASONS {
                faults.insert((f, r.name()), 0);
            }
        }
        Self {
            faults,
            link_problems: LINK_PROBLEMS.iter().map(|k| (*k, 0)).collect(),
            link_recoveries: 0,
            overrun_faults: 0,
            retunes: 0,
            requests_rejected: 0,
            events_missed: 0,
        }
    }
}

impl EventCounts {
    /// Counts one event.
    pub fn record(&mut self, ev: &EngineEvent) {
        match *ev {
            EngineEvent::FingerState {
                finger,
                to: FingerState::Fault(r),
                ..
            } => *self.faults.entry((finger.index(), r.name())).or_default() += 1,
            EngineEvent::LinkProblem { kind, .. } => {
                *self
                    .link_problems
                    .entry(link_problem_name(kind))
                    .or_default() += 1
            }
            EngineEvent::LinkRecovered { .. } => self.link_recoveries += 1,
            EngineEvent::OverrunFault { .. } => self.overrun_faults += 1,
            EngineEvent::Retuned { .. } => self.retunes += 1,
            EngineEvent::Rejected { .. } => self.requests_rejected += 1,
            _ => {}
        }
    }
}

/// A histogram as Prometheus buckets, in seconds: (sum, count, per-bucket counts). The RT
/// histogram has 1 µs bins of truncated values (bin i holds [i, i + 1) µs), so `le = b µs`
/// counts bins `0..b`: every sample counted is below b, none is counted early. Bounds at or past
/// the bin limit are left out (the overflow cannot be split); `+Inf` is the total.
pub fn prometheus_buckets(h: &Histogram, bounds_us: &[u64]) -> (f64, u64, Vec<(f64, u64)>) {
    let bins = h.bins();
    let mut out = Vec::with_capacity(bounds_us.len());
    let mut from = 0usize;
    for &b in bounds_us {
        let Ok(to) = usize::try_from(b) else { break };
        if to > bins.len() || to < from {
            break;
        }
        let n: u64 = bins[from..to].iter().sum();
        out.push((b as f64 / 1e6, n));
        from = to;
    }
    (h.sum_ns() as f64 * 1e-9, h.count(), out)
}

/// One scrape's data.
#[derive(Debug)]
struct Snapshot {
    status: EngineStatus,
    stats: Option<(u64, Box<RtStats>)>,
    events: EventCounts,
    reloads: (u64, u64, u64),
    stats_errors: u64,
}

fn counter(e: &mut DescriptorEncoder, name: &str, help: &str, v: u64) -> fmt::Result {
    ConstCounter::new(v).encode(e.encode_descriptor(name, help, None, MetricType::Counter)?)
}

fn gauge<V>(e: &mut DescriptorEncoder, name: &str, help: &str, v: V) -> fmt::Result
where
    ConstGauge<V>: EncodeMetric,
{
    ConstGauge::new(v).encode(e.encode_descriptor(name, help, None, MetricType::Gauge)?)
}

type Labels = Vec<(&'static str, String)>;

fn family<T: EncodeMetric>(
    e: &mut DescriptorEncoder,
    name: &str,
    help: &str,
    kind: MetricType,
    items: impl IntoIterator<Item = (Labels, T)>,
) -> fmt::Result {
    let mut d = e.encode_descriptor(name, help, None, kind)?;
    for (labels, m) in items {
        m.encode(d.encode_family(&labels)?)?;
    }
    Ok(())
}

fn finger_label(i: usize) -> Labels {
    vec![("finger", i.to_string())]
}

fn histogram(e: &mut DescriptorEncoder, name: &str, help: &str, h: &Histogram) -> fmt::Result {
    let (sum, count, buckets) = prometheus_buckets(h, &BUCKETS_US);
    e.encode_descriptor(name, help, None, MetricType::Histogram)?
        .encode_histogram::<NoLabelSet>(sum, count, &buckets, None)
}

impl Collector for Snapshot {
    fn encode(&self, mut e: DescriptorEncoder) -> fmt::Result {
        let s = &self.status;
        let e = &mut e;
        counter(e, "cycles", "RT loop cycles run", s.cycles)?;
        counter(
            e,
            "overruns",
            "Cycles whose execution time exceeded the period",
            s.rt.overruns,
        )?;
        counter(
            e,
            "missed_periods",
            "Periods skipped because the loop was late (never run as a burst)",
            s.rt.missed_periods,
        )?;
        gauge(
            e,
            "overrun_fault",
            "1 while the overrun detector has latched its fault",
            i64::from(s.rt.overrun_fault),
        )?;
        counter(
            e,
            "overrun_faults",
            "Times the overrun detector latched",
            self.events.overrun_faults,
        )?;
        gauge(
            e,
            "wake_latency_last_seconds",
            "Wake-up latency of the latest cycle",
            s.wake_latency_ns as f64 * 1e-9,
        )?;
        gauge(
            e,
            "exec_time_last_seconds",
            "Execution time of the latest complete cycle",
            s.exec_ns as f64 * 1e-9,
        )?;
        if let Some((cycle, st)) = &self.stats {
            histogram(
                e,
                "wake_latency_seconds",
                "Wake-up latency (now - deadline) of every cycle since start",
                &st.wake_latency,
            )?;
            histogram(
                e,
                "exec_time_seconds",
                "Execution time (wake-up to the next wait) of every cycle since start",
                &st.exec_time,
            )?;
            gauge(
                e,
                "histogram_cycle",
                "Cycle at which the histograms were copied from the RT thread",
                *cycle,
            )?;
        }
        counter(
            e,
            "stats_errors",
            "Histogram copies the RT loop did not answer in time",
            self.stats_errors,
        )?;
        family(
            e,
            "finger_mode",
            "1 for the finger's current mode (idle, tracking, open_loop, homing, fault)",
            MetricType::Gauge,
            s.fingers.iter().enumerate().flat_map(|(i, f)| {
                let now = match f.state {
                    FingerState::Idle => "idle",
                    FingerState::Tracking => "tracking",
                    FingerState::OpenLoop => "open_loop",
                    FingerState::Homing => "homing",
                    FingerState::Fault(_) => "fault",
                };
                ["idle", "tracking", "open_loop", "homing", "fault"].map(|m| {
                    let mut l = finger_label(i);
                    l.push(("mode", m.to_string()));
                    (l, ConstGauge::new(i64::from(m == now)))
                })
            }),
        )?;
        family(
            e,
            "finger_faults",
            "Faults entered, by finger and reason",
            MetricType::Counter,
            self.events.faults.iter().map(|(&(i, r), &n)| {
                let mut l = finger_label(i);
                l.push(("reason", r.to_string()));
                (l, ConstCounter::new(n))
            }),
        )?;
        family(
            e,
            "finger_position_mm",
            "Measured stroke",
            MetricType::Gauge,
            s.fingers
                .iter()
                .enumerate()
                .map(|(i, f)| (finger_label(i), ConstGauge::new(f.position_mm))),
        )?;
        family(
            e,
            "finger_feedback_age_cycles",
            "Cycles since the finger's last fresh feedback",
            MetricType::Gauge,
            s.fingers
                .iter()
                .enumerate()
                .map(|(i, f)| (finger_label(i), ConstGauge::new(f.feedback_age_cycles))),
        )?;
        family(
            e,
            "bound_exits",
            "Times the error left the prescribed bound",
            MetricType::Counter,
            s.fingers
                .iter()
                .enumerate()
                .map(|(i, f)| (finger_label(i), ConstCounter::new(u64::from(f.bound_exits)))),
        )?;
        family(
            e,
            "bound_reopens",
            "Times the envelope was reopened after a bound exit",
            MetricType::Counter,
            s.fingers.iter().enumerate().map(|(i, f)| {
                (
                    finger_label(i),
                    ConstCounter::new(u64::from(f.bound_reopens)),
                )
            }),
        )?;
        let l = &s.link;
        counter(
            e,
            "link_frames_received",
            "Valid frames received",
            l.frames_in,
        )?;
        counter(e, "link_frames_sent", "Frames sent", l.frames_out)?;
        family(
            e,
            "link_receive_errors",
            "Received data discarded, by kind",
            MetricType::Counter,
            [
                ("bad_crc", l.bad_crc),
                ("bad_cobs", l.bad_cobs),
                ("bad_length", l.bad_length),
                ("bad_payload", l.bad_payload),
                ("oversize", l.oversize),
                ("unknown_type", l.unknown_types),
                ("foreign_id", l.foreign_ids),
                ("wrong_direction", l.wrong_direction),
                ("duplicate_seq", l.duplicate_seq),
            ]
            .map(|(k, v)| (vec![("kind", k.to_string())], ConstCounter::new(v))),
        )?;
        counter(
            e,
            "link_late_feedback",
            "Feedback echoing an older command's sequence number",
            l.late_seq,
        )?;
        counter(
            e,
            "link_resyncs",
            "Serial decoder resynchronisations",
            l.resyncs,
        )?;
        counter(
            e,
            "link_dropped_bytes",
            "Serial bytes discarded",
            l.dropped_bytes,
        )?;
        counter(
            e,
            "link_send_would_block",
            "Sends refused because the transmit path was full",
            l.would_block,
        )?;
        counter(
            e,
            "link_silences",
            "Episodes of commands unanswered past the silence timeout",
            l.silences,
        )?;
        gauge(
            e,
            "link_problem",
            "1 while the link reports a problem",
            i64::from(s.link_problem),
        )?;
        family(
            e,
            "link_problems",
            "Link problems reported, by kind",
            MetricType::Counter,
            self.events
                .link_problems
                .iter()
                .map(|(k, n)| (vec![("kind", k.to_string())], ConstCounter::new(*n))),
        )?;
        counter(
            e,
            "link_recoveries",
            "Times the link worked again after a problem",
            self.events.link_recoveries,
        )?;
        gauge(
            e,
            "mcu_faults",
            "The MCU's status fault bits",
            i64::from(s.mcu_faults),
        )?;
        gauge(
            e,
            "estop",
            "1 while the e-stop is latched",
            i64::from(s.estop),
        )?;
        let (applied, partly, rejected) = self.reloads;
        family(
            e,
            "reloads",
            "Configuration reloads, by outcome",
            MetricType::Counter,
            [
                ("applied", applied),
                ("partly_applied", partly),
                ("rejected", rejected),
            ]
            .map(|(k, v)| (vec![("outcome", k.to_string())], ConstCounter::new(v))),
        )?;
        counter(
            e,
            "retunes",
            "Controller swaps the RT loop acknowledged",
            self.events.retunes,
        )?;
        counter(
            e,
            "requests_rejected",
            "Requests the RT loop refused",
            self.events.requests_rejected,
        )?;
        let d = &s.drops;
        family(
            e,
            "queue_dropped",
            "Messages the RT thread could not hand to the service (queue full)",
            MetricType::Counter,
            [("samples", d.samples_dropped), ("events", d.events_dropped)]
                .map(|(k, v)| (vec![("queue", k.to_string())], ConstCounter::new(v))),
        )?;
        counter(
            e,
            "commands_deferred",
            "Commands left for a later cycle (per-cycle budget or hand-back room)",
            d.commands_deferred,
        )?;
        counter(
            e,
            "metrics_events_missed",
            "Engine events this endpoint missed (its subscription lagged)",
            self.events.events_missed,
        )
    }
}

/// Renders one snapshot in the Prometheus text format, names prefixed `tpgd_`.
fn render(snap: Snapshot) -> Result<String, fmt::Error> {
    let mut reg = Registry::with_prefix("tpgd");
    reg.register_collector(Box::new(snap));
    let mut out = String::new();
    prometheus_client::encoding::prometheus_text::encode(&mut out, &reg)?;
    Ok(out)
}

/// The endpoint's state, shared by its connections.
struct Endpoint {
    h: ServiceHandles,
    events: Mutex<EventCounts>,
    /// The last histogram copy and when it was taken; the lock also keeps scrapes from asking
    /// the RT loop for copies in parallel.
    stats: tokio::sync::Mutex<Option<(Instant, u64, Box<RtStats>)>>,
    stats_errors: std::sync::atomic::AtomicU64,
    stats_interval: Duration,
}

impl Endpoint {
    async fn snapshot(&self) -> Snapshot {
        let stats = {
            let mut cache = self.stats.lock().await;
            let stale = cache
                .as_ref()
                .is_none_or(|(t, _, _)| t.elapsed() >= self.stats_interval);
            if stale {
                match self.h.stats(ACK_TIMEOUT).await {
                    Ok((cycle, st)) => *cache = Some((Instant::now(), cycle, st)),
                    Err(e) => {
                        self.stats_errors
                            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        tracing::debug!("metrics: no histogram copy: {e}");
                    }
                }
            }
            cache.as_ref().map(|(_, c, s)| (*c, s.clone()))
        };
        Snapshot {
            status: self.h.status(),
            stats,
            events: self
                .events
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
            reloads: self.h.reloads.get(),
            stats_errors: self.stats_errors.load(std::sync::atomic::Ordering::Relaxed),
        }
    }

    async fn handle(&self, req: Request<Incoming>) -> Response<Full<Bytes>> {
        let plain = |code: StatusCode, text: &str| {
            let mut r = Response::new(Full::new(Bytes::from(text.to_string())));
            *r.status_mut() = code;
            r.headers_mut().insert(
                header::CONTENT_TYPE,
                header::HeaderValue::from_static("text/plain; charset=utf-8"),
            );
            r
        };
        if req.uri().path() != "/metrics" {
            return plain(
                StatusCode::NOT_FOUND,
                "tpgd serves its Prometheus metrics at /metrics\n",
            );
        }
        if req.method() != Method::GET && req.method() != Method::HEAD {
            let mut r = plain(
                StatusCode::METHOD_NOT_ALLOWED,
                "/metrics answers GET and HEAD\n",
            );
            r.headers_mut()
                .insert(header::ALLOW, header::HeaderValue::from_static("GET, HEAD"));
            return r;
        }
        match render(self.snapshot().await) {
            Ok(text) => {
                let mut r = Response::new(Full::new(Bytes::from(text)));
                r.headers_mut().insert(
                    header::CONTENT_TYPE,
                    header::HeaderValue::from_static(
                        prometheus_client::encoding::prometheus_text::CONTENT_TYPE,
                    ),
                );
                r
            }
            Err(_) => plain(
                StatusCode::INTERNAL_SERVER_ERROR,
                "the metrics could not be encoded\n",
            ),
        }
    }
}

/// Counts the engine's events until shutdown.
async fn count_events(ep: Arc<Endpoint>) {
    use tokio::sync::broadcast::error::RecvError;
    let mut rx = ep.h.subscribe_events();
    loop {
        let ev = tokio::select! {
            ev = rx.recv() => ev,
            _ = ep.h.shutting_down() => return,
        };
        let mut c = ep.events.lock().unwrap_or_else(|p| p.into_inner());
        match ev {
            Ok(ev) => c.record(&ev),
            Err(RecvError::Lagged(n)) => c.events_missed += n,
            Err(RecvError::Closed) => return,
        }
    }
}

/// The endpoint as a service task: binds `metrics.listen` (a failure stops the daemon, naming
/// the key) and serves until shutdown.
pub fn task(cfg: MetricsConfig) -> ServiceTask {
    Box::new(move |h| Box::pin(serve(h, cfg)))
}

async fn serve(h: ServiceHandles, cfg: MetricsConfig) {
    let addr = match cfg.listen_addr() {
        Ok(a) => a,
        Err(e) => return h.fail(e.to_string()),
    };
    let listener = match TcpListener::bind(addr).await {
        Ok(l) => l,
        Err(e) => {
            return h.fail(format!(
                "metrics.listen = {:?}: cannot listen there: {e}",
                cfg.listen
            ))
        }
    };
    let local = listener.local_addr().unwrap_or(addr);
    tracing::info!("metrics endpoint listening on http://{local}/metrics");
    let ep = Arc::new(Endpoint {
        h: h.clone(),
        events: Mutex::new(EventCounts::default()),
        stats: tokio::sync::Mutex::new(None),
        stats_errors: std::sync::atomic::AtomicU64::new(0),
        stats_interval: Duration::from_millis(u64::from(cfg.stats_interval_ms)),
    });
    tokio::spawn(count_events(ep.clone()));
    let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    loop {
        let (stream, _) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // EMFILE and the like: back off rather than spin.
                    tracing::warn!("metrics endpoint: accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = h.shutting_down() => return,
        };
        let Ok(permit) = slots.clone().try_acquire_owned() else {
            drop(stream);
            continue;
        };
        let ep = ep.clone();
        tokio::spawn(async move {
            let _permit = permit;
            let io = hyper_util::rt::TokioIo::new(stream);
            let svc = hyper::service::service_fn(|req| {
                let ep = ep.clone();
                async move { Ok::<_, Infallible>(ep.handle(req).await) }
            });
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(HEADER_TIMEOUT)
                .serve_connection(io, svc);
            let _ = tokio::time::timeout(CONNECTION_LIFETIME, conn).await;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_count_only_samples_below_their_bound() {
        let mut h = Histogram::new(100).unwrap();
        for ns in [4_999, 5_000, 9_999, 10_500, 99_999, 150_000] {
            h.record_ns(ns);
        }
        let (sum, count, b) = prometheus_buckets(&h, &BUCKETS_US);
        assert_eq!(count, 6);
        assert!((sum - 280_497e-9).abs() < 1e-12, "{sum}");
        // 5, 10, 20, 50, 100 µs fit a 100-bin histogram; 200 µs and up cannot be split off
        // the overflow (150 µs) and are left to +Inf.
        let want = [(5e-6, 1), (10e-6, 2), (20e-6, 1), (50e-6, 0), (100e-6, 1)];
        assert_eq!(b.len(), want.len(), "{b:?}");
        for ((le, n), (wle, wn)) in b.iter().zip(want) {
            assert!((le - wle).abs() < 1e-15 && *n == wn, "{b:?}");
        }
    }

    #[test]
    fn every_fault_reason_has_its_own_name() {
        // FAULT_REASONS is the control crate's ALL, checked complete there at compile time.
        let names: std::collections::BTreeSet<_> = FAULT_REASONS.iter().map(|r| r.name()).collect();
        assert_eq!(names.len(), FAULT_REASONS.len());
    }

    #[test]
    fn events_are_counted_by_finger_and_reason() {
        use crate::protocol::FingerId;
        let mut c = EventCounts::default();
        assert_eq!(c.faults.len(), FINGERS * FAULT_REASONS.len());
        let f1 = FingerId::new(1).unwrap();
        for to in [
            FingerState::Fault(FaultReason::SensorFault(4)),
            FingerState::Fault(FaultReason::SensorFault(1)),
            FingerState::Tracking,
        ] {
            c.record(&EngineEvent::FingerState {
                finger: f1,
                cycle: 1,
                from: FingerState::Idle,
                to,
            });
        }
        c.record(&EngineEvent::LinkProblem {
            cycle: 2,
            kind: LinkEventKind::Silent { silent_us: 9 },
        });
        assert_eq!(c.faults[&(1, "sensor_fault")], 2);
        assert_eq!(c.faults.values().sum::<u64>(), 2);
        assert_eq!(c.link_problems["silent"], 1);
    }

    #[test]
    fn a_snapshot_renders_as_prometheus_text() {
        let mut status = EngineStatus {
            cycles: 1234,
            ..Default::default()
        };
        status.fingers[2].state = FingerState::Fault(FaultReason::EStop);
        status.link.frames_in = 77;
        let mut st = Box::new(RtStats::new(1000).unwrap());
        st.wake_latency.record_ns(12_000);
        let text = render(Snapshot {
            status,
            stats: Some((1200, st)),
            events: EventCounts::default(),
            reloads: (3, 0, 1),
            stats_errors: 0,
        })
        .unwrap();
        for line in [
            "# TYPE tpgd_cycles_total counter",
            "tpgd_cycles_total 1234",
            "# TYPE tpgd_wake_latency_seconds histogram",
            "tpgd_wake_latency_seconds_bucket{le=\"1e-05\"} 0",
            "tpgd_wake_latency_seconds_bucket{le=\"2e-05\"} 1",
            "tpgd_wake_latency_seconds_count 1",
            "tpgd_finger_mode{finger=\"2\",mode=\"fault\"} 1",
            "tpgd_finger_mode{finger=\"2\",mode=\"idle\"} 0",
            "tpgd_link_frames_received_total 77",
            "tpgd_reloads_total{outcome=\"rejected\"} 1",
        ] {
            assert!(
                text.lines().any(|l| l == line),
                "{line} missing in:\n{text}"
            );
        }
    }
}
