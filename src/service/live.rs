//! The optional Foxglove live view (`[live]`, docs/operating.md "Live view"): the `foxglove` SDK's
//! WebSocket server on the service runtime. It speaks the published `foxglove.websocket.v1`
//! protocol under the name the SDK negotiates, `foxglove.sdk.v1` (the same messages; a client
//! offering only the old name is refused by the SDK's handshake).
//!
//! # Channels
//! Exactly the telemetry channels of [`super::telemetry`] (the ones MCAP recordings carry):
//! `/tpgd/finger/N` from the sample broadcast ([`ServiceHandles::subscribe_samples`]), every
//! `live.decimation`-th sample; `/tpgd/rt` and `/tpgd/status` from the lock-free status snapshot
//! every `live.status_period_ms`. JSON messages with their derived JSON Schemas. A channel is
//! encoded only while a client subscribes to it, and the RT thread does nothing new for any of
//! it: it fills the sample queue it always fills.
//!
//! # Parameters
//! Each finger's gains and envelope parameters ([`PARAMETER_KEYS`]) are Foxglove parameters
//! named `finger.N.controller.<key>` (config key `finger[N].controller.<key>`). A client's
//! `setParameters` becomes one job of the reload worker, an edit of the running configuration
//! ([`crate::service::reload_worker::reload_edit`]): validated whole, swapped bumplessly (λ and μ restart the
//! controller, as a reload of the file would), acknowledged by the RT loop, counted among the
//! reloads and shown in `status.last_reload` (trigger `parameters`). The client gets the values
//! then in force: the new ones, or on a refusal the unchanged ones and an error status with the
//! reason (the same message a file with that value would get). Parameter changes are not
//! written to the file: the next reload of the file sets the file's values back.
//!
//! # A slow client
//! The SDK queues each client's messages in a bounded queue of `live.client_backlog` messages
//! and drops the oldest when it is full; a client whose control queue (status, parameter
//! answers) fills is disconnected. Logging a message is a non-blocking push into those queues,
//! so a client that stops reading costs at most that many messages of memory (plus the kernel's
//! socket send buffer) and slows neither the publisher nor, in any case, the RT thread (which
//! never waits for the service side).

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use foxglove::websocket::{
    AnyClient, GetParametersResponder, Parameter, ParameterHandler, ParameterValue,
    SetParametersResponder,
};
use foxglove::{Context, PartialMetadata, RawChannel, Schema, WebSocketServerHandle};
use tokio::sync::broadcast::error::RecvError;

use crate::config::{Config, LiveConfig};
use crate::control::ControllerParams;
use crate::protocol::FINGERS;
use crate::service::handles::{ServiceHandles, ServiceTask};
use crate::service::recording::Gaps;
use crate::service::reload::Trigger;
use crate::service::telemetry::{self, ChannelKind, Encoder, RtMessage, StatusMessage};

/// The controller keys offered as parameters, relative to `finger[N].controller`: the FOPID's
/// gains and orders (eqs. 9–18), the AC-PPF envelope (eqs. 1–3: ρ0, ρ∞, the convergence time
/// t0 and β1, β2) and the conventional envelope of `cppc`.
pub const PARAMETER_KEYS: [&str; 13] = [
    "fopid.kp",
    "fopid.ki",
    "fopid.kd",
    "fopid.lambda",
    "fopid.mu",
    "ac_ppf.rho0_mm",
    "ac_ppf.rho_inf_mm",
    "ac_ppf.t0_s",
    "ac_ppf.beta1",
    "ac_ppf.beta2",
    "conventional_ppf.rho0_mm",
    "conventional_ppf.rho_inf_mm",
    "conventional_ppf.decay_per_s",
];

/// How long a `setParameters` waits for the reload worker (one acknowledged swap per finger).
const SET_TIMEOUT: Duration = Duration::from_secs(15);

fn field_mut<'a>(c: &'a mut ControllerParams, key: &str) -> Option<&'a mut f64> {
    Some(match key {
        "fopid.kp" => &mut c.fopid.kp,
        "fopid.ki" => &mut c.fopid.ki,
        "fopid.kd" => &mut c.fopid.kd,
        "fopid.lambda" => &mut c.fopid.lambda,
        "fopid.mu" => &mut c.fopid.mu,
        "ac_ppf.rho0_mm" => &mut c.ac_ppf.rho0_mm,
        "ac_ppf.rho_inf_mm" => &mut c.ac_ppf.rho_inf_mm,
        "ac_ppf.t0_s" => &mut c.ac_ppf.t0_s,
        "ac_ppf.beta1" => &mut c.ac_ppf.beta1,
        "ac_ppf.beta2" => &mut c.ac_ppf.beta2,
        "conventional_ppf.rho0_mm" => &mut c.conventional_ppf.rho0_mm,
        "conventional_ppf.rho_inf_mm" => &mut c.conventional_ppf.rho_inf_mm,
        "conventional_ppf.decay_per_s" => &mut c.conventional_ppf.decay_per_s,
        _ => return None,
    })
}

/// One parameter: which finger, which controller key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamName {
    /// Finger index.
    pub finger: usize,
    /// One of [`PARAMETER_KEYS`].
    pub key: &'static str,
}

impl ParamName {
    /// `finger.N.controller.<key>` → the parameter, if it is one.
    pub fn parse(name: &str) -> Option<ParamName> {
        let rest = name.strip_prefix("finger.")?;
        let (n, key) = rest.split_once(".controller.")?;
        let finger: usize = n.parse().ok().filter(|f| *f < FINGERS)?;
        let key = PARAMETER_KEYS.into_iter().find(|k| *k == key)?;
        Some(ParamName { finger, key })
    }

    /// The Foxglove parameter name.
    pub fn name(&self) -> String {
        format!("finger.{}.controller.{}", self.finger, self.key)
    }

    /// The config key path it stands for.
    pub fn config_key(&self) -> String {
        format!("finger[{}].controller.{}", self.finger, self.key)
    }

    /// Its value in `c`.
    pub fn get(&self, c: &Config) -> Option<f64> {
        let mut p = c.finger.get(self.finger)?.controller.clone();
        field_mut(&mut p, self.key).map(|v| *v)
    }

    /// Sets it in `c` (no check: the reload worker checks the whole configuration).
    pub fn set(&self, c: &mut Config, v: f64) {
        if let Some(f) = c.finger.get_mut(self.finger) {
            if let Some(x) = field_mut(&mut f.controller, self.key) {
                *x = v;
            }
        }
    }

    /// Every parameter, finger by finger.
    pub fn all() -> impl Iterator<Item = ParamName> {
        (0..FINGERS).flat_map(|finger| {
            PARAMETER_KEYS
                .into_iter()
                .map(move |key| ParamName { finger, key })
        })
    }
}

/// The requested values of a `setParameters`, or why the request is refused before any
/// validation (a name that is no parameter, a value that is not a number).
pub fn parse_request(params: &[Parameter]) -> Result<Vec<(ParamName, f64)>, String> {
    let mut out = Vec::with_capacity(params.len());
    for p in params {
        let Some(name) = ParamName::parse(&p.name) else {
            return Err(format!(
                "{:?} is not a parameter of tpgd: the parameters are finger.N.controller.KEY \
                 with N in 0..={} and KEY one of {}",
                p.name,
                FINGERS - 1,
                PARAMETER_KEYS.join(", ")
            ));
        };
        let v = match &p.value {
            Some(ParameterValue::Float64(v)) => *v,
            Some(ParameterValue::Integer(i)) => *i as f64,
            other => {
                return Err(format!(
                    "{} (config key {}): the value must be a number, got {other:?}",
                    p.name,
                    name.config_key()
                ))
            }
        };
        out.push((name, v));
    }
    Ok(out)
}

fn values(c: &Config, names: impl IntoIterator<Item = ParamName>) -> Vec<Parameter> {
    names
        .into_iter()
        .filter_map(|n| n.get(c).map(|v| Parameter::float64(n.name(), v)))
        .collect()
}

/// The running server, once started (the parameter handler publishes through it).
type ServerSlot = Arc<Mutex<Option<WebSocketServerHandle>>>;

fn publish(server: &ServerSlot, params: Vec<Parameter>) {
    if let Some(s) = server.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
        s.publish_parameter_values(params);
    }
}

/// The parameter handler: reads from the running configuration, writes through the reload
/// worker (module doc, "Parameters").
struct Params {
    h: ServiceHandles,
    runtime: tokio::runtime::Handle,
    server: ServerSlot,
}

impl ParameterHandler for Params {
    fn get(
        &self,
        _client: AnyClient,
        names: Vec<String>,
        _request_id: Option<String>,
        responder: GetParametersResponder,
    ) {
        let cfg = self.h.config_snapshot();
        let out = if names.is_empty() {
            values(&cfg, ParamName::all())
        } else {
            values(&cfg, names.iter().filter_map(|n| ParamName::parse(n)))
        };
        responder.respond(out);
    }

    fn set(
        &self,
        client: AnyClient,
        parameters: Vec<Parameter>,
        _request_id: Option<String>,
        responder: SetParametersResponder,
    ) {
        // Answered from a task: the SDK calls this on the client's poll loop, which must not
        // wait for the RT loop's acknowledgement.
        let h = self.h.clone();
        let server = self.server.clone();
        self.runtime.spawn(async move {
            let current = set_parameters(&h, &server, &client, &parameters).await;
            responder.respond(current);
        });
    }
}

/// One `setParameters`: applied through the reload worker; returns the values in force after
/// it (new on success, unchanged on a refusal, which the client also gets as an error status).
async fn set_parameters(
    h: &ServiceHandles,
    server: &ServerSlot,
    client: &AnyClient,
    parameters: &[Parameter],
) -> Vec<Parameter> {
    let names: Vec<ParamName> = parameters
        .iter()
        .filter_map(|p| ParamName::parse(&p.name))
        .collect();
    let outcome = match parse_request(parameters) {
        Err(why) => Err(why),
        Ok(req) => {
            let edit = Box::new(move |c: &mut Config| {
                for (n, v) in &req {
                    n.set(c, *v);
                }
            });
            match crate::service::reload_worker::reload_edit(
                h,
                Trigger::Parameters,
                edit,
                SET_TIMEOUT,
            )
            .await
            {
                Ok(r) if !r.applied => Err(r.error.unwrap_or_default()),
                Ok(r) => Ok(r.error),
                Err(e) => Err(e.message),
            }
        }
    };
    let current = values(&h.config_snapshot(), names);
    match outcome {
        Ok(partly) => {
            if let Some(e) = partly {
                client.send_warning(format!("setParameters partly applied: {e}"));
            }
            tracing::info!(
                parameters = ?current.iter().map(|p| p.name.as_str()).collect::<Vec<_>>(),
                "live view: parameters set"
            );
            publish(server, current.clone());
        }
        Err(why) => {
            tracing::warn!("live view: setParameters refused: {why}");
            client.send_error(format!(
                "setParameters refused, the running parameters are unchanged: {why}"
            ));
        }
    }
    current
}

/// The server as a service task: binds `live.listen` (a failure stops the daemon, naming the
/// key) and publishes until shutdown.
pub fn task(cfg: LiveConfig) -> ServiceTask {
    Box::new(move |h| Box::pin(serve(h, cfg)))
}

/// The telemetry channels, built in the live view's own context (not the SDK's global one).
fn build_channels(ctx: &Arc<Context>) -> Result<Vec<(ChannelKind, Arc<RawChannel>)>, String> {
    telemetry::channels()
        .into_iter()
        .map(|c| {
            ctx.channel_builder(c.topic)
                .message_encoding(telemetry::MESSAGE_ENCODING)
                .schema(Schema::new(
                    c.schema_name,
                    telemetry::SCHEMA_ENCODING,
                    c.schema.into_bytes(),
                ))
                .build_raw()
                .map(|ch| (c.kind, ch))
                .map_err(|e| format!("live view: channel {}: {e}", c.topic))
        })
        .collect()
}

async fn serve(h: ServiceHandles, cfg: LiveConfig) {
    let addr: SocketAddr = match cfg.listen_addr() {
        Ok(a) => a,
        Err(e) => return h.fail(e.to_string()),
    };
    let ctx = Context::new();
    let channels = match build_channels(&ctx) {
        Ok(c) => c,
        Err(e) => return h.fail(e),
    };
    let server_slot: ServerSlot = Arc::new(Mutex::new(None));
    let params = Arc::new(Params {
        h: h.clone(),
        runtime: tokio::runtime::Handle::current(),
        server: server_slot.clone(),
    });
    let started = ctx
        .websocket_server()
        .name("tpgd")
        // The SDK binds "HOST:PORT" as text: an IPv6 host needs its brackets.
        .bind(
            match addr {
                SocketAddr::V4(a) => a.ip().to_string(),
                SocketAddr::V6(a) => format!("[{}]", a.ip()),
            },
            addr.port(),
        )
        .message_backlog_size(cfg.client_backlog as usize)
        .parameter_handler(params)
        .start()
        .await;
    let server = match started {
        Ok(s) => s,
        Err(e) => {
            return h.fail(format!(
                "live.listen = {:?}: cannot listen there: {e}",
                cfg.listen
            ))
        }
    };
    tracing::info!(
        "live view listening on ws://{} (subprotocol foxglove.sdk.v1)",
        SocketAddr::new(addr.ip(), server.port())
    );
    *server_slot.lock().unwrap_or_else(|p| p.into_inner()) = Some(server);

    let fingers: Vec<Arc<RawChannel>> = (0..FINGERS)
        .filter_map(|i| {
            channels
                .iter()
                .find(|(k, _)| *k == ChannelKind::Finger(i))
                .map(|(_, c)| c.clone())
        })
        .collect();
    let find = |kind| {
        channels
            .iter()
            .find(|(k, _)| *k == kind)
            .map(|(_, c)| c.clone())
    };
    let (Some(rt), Some(status)) = (find(ChannelKind::Rt), find(ChannelKind::Status)) else {
        return h.fail("live view: the telemetry channels are incomplete");
    };
    let telemetry_decimation = h.config_snapshot().telemetry.sample_decimation;
    let samples = tokio::spawn(publish_samples(
        h.clone(),
        fingers,
        cfg.decimation,
        telemetry_decimation,
    ));
    let period = Duration::from_millis(u64::from(cfg.status_period_ms));
    let statuses = tokio::spawn(publish_status(h.clone(), rt, status, period));
    h.shutting_down().await;
    samples.abort();
    statuses.abort();
    let handle = server_slot.lock().unwrap_or_else(|p| p.into_inner()).take();
    if let Some(s) = handle {
        // Closes every connection now (the runtime is about to be shut down).
        drop(s.stop());
    }
}

/// Wall-clock time of the control clock's t = 0, ns since the epoch, fixed at the first sample:
/// Foxglove orders messages by log time, and this keeps the control clock's spacing exactly.
fn epoch_offset_ns(t_s: f64) -> u64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    now.saturating_sub((t_s * 1e9) as u64)
}

/// The finger channels: every `decimation`-th sample of the broadcast, each finger encoded only
/// while someone subscribes to it. `lost_samples` counts what never reached this task (the
/// broadcast lagged, the RT queue was full) since the previous published sample.
async fn publish_samples(
    h: ServiceHandles,
    fingers: Vec<Arc<RawChannel>>,
    decimation: u32,
    telemetry_decimation: u32,
) {
    let mut rx = h.subscribe_samples();
    let mut gaps = Gaps::new(telemetry_decimation);
    let mut enc = Encoder::new();
    let mut lost = 0u64;
    let mut skip = 0u32;
    let mut offset = None;
    loop {
        let batch = match rx.recv().await {
            Ok(b) => b,
            Err(RecvError::Lagged(_)) => continue,
            Err(RecvError::Closed) => return,
        };
        for s in batch.iter() {
            lost += gaps.lost_before(s.cycle);
            if skip > 0 {
                skip -= 1;
                continue;
            }
            skip = decimation.saturating_sub(1);
            let base = *offset.get_or_insert_with(|| epoch_offset_ns(s.t_s));
            let meta = PartialMetadata::with_log_time(base.saturating_add((s.t_s * 1e9) as u64));
            for (i, ch) in fingers.iter().enumerate() {
                if ch.has_sinks() {
                    ch.log_with_meta(enc.finger(s, i, lost), meta);
                }
            }
            lost = 0;
        }
    }
}

/// The status and RT-statistics channels, from the status snapshot every `period`.
async fn publish_status(
    h: ServiceHandles,
    rt: Arc<RawChannel>,
    status: Arc<RawChannel>,
    period: Duration,
) {
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut enc = Encoder::new();
    loop {
        tick.tick().await;
        if !rt.has_sinks() && !status.has_sinks() {
            continue;
        }
        let s = h.status();
        if rt.has_sinks() {
            rt.log(enc.encode(&RtMessage::new(&s)));
        }
        if status.has_sinks() {
            status.log(enc.encode(&StatusMessage::new(&s)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_names_map_to_config_keys_and_back() {
        let cfg = Config::embedded().unwrap();
        let all: Vec<ParamName> = ParamName::all().collect();
        assert_eq!(all.len(), FINGERS * PARAMETER_KEYS.len());
        for n in &all {
            assert_eq!(ParamName::parse(&n.name()).as_ref(), Some(n));
            // Every key is a real field, read and written.
            let v = n.get(&cfg).unwrap();
            let mut c = cfg.clone();
            n.set(&mut c, v + 1.0);
            assert_eq!(n.get(&c), Some(v + 1.0), "{}", n.name());
            // ... and a config key path the diff names.
            let d = crate::config::diff(&cfg, &c);
            assert_eq!(
                d.fingers[n.finger].controller_keys,
                vec![n.config_key()],
                "{}",
                n.name()
            );
        }
        assert_eq!(
            ParamName::parse("finger.0.controller.fopid.kp")
                .unwrap()
                .config_key(),
            "finger[0].controller.fopid.kp"
        );
        for bad in [
            "finger.3.controller.fopid.kp",
            "finger.0.controller.fopid.u_min_v",
            "finger.x.controller.fopid.kp",
            "fopid.kp",
        ] {
            assert!(ParamName::parse(bad).is_none(), "{bad}");
        }
    }

    #[test]
    fn a_request_names_parameters_and_numbers_or_is_refused_saying_why() {
        let ok = parse_request(&[
            Parameter::float64("finger.1.controller.fopid.kp", 0.5),
            Parameter::integer("finger.2.controller.ac_ppf.rho0_mm", 40),
        ])
        .unwrap();
        assert_eq!(ok[0].1, 0.5);
        assert_eq!(
            ok[1],
            (
                ParamName::parse("finger.2.controller.ac_ppf.rho0_mm").unwrap(),
                40.0
            )
        );
        let e = parse_request(&[Parameter::float64("finger.0.controller.gain", 1.0)]).unwrap_err();
        assert!(
            e.contains("not a parameter of tpgd") && e.contains("fopid.kp"),
            "{e}"
        );
        let e = parse_request(&[Parameter::string("finger.0.controller.fopid.kp", "high")])
            .unwrap_err();
        assert!(
            e.contains("finger[0].controller.fopid.kp") && e.contains("must be a number"),
            "{e}"
        );
    }
}
