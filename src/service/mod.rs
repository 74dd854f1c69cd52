//! The non-real-time side of the daemon (tokio): configuration reload, the operator API,
//! telemetry and the systemd integration. It talks to the RT thread only through bounded
//! channels and atomics, and never blocks the RT thread (docs/architecture.md "Threads").

/// Unix-socket JSON-lines API: request/reply types, server, client call (docs/api.md).
pub mod api;
/// The daemon's API backend on the engine's service end, and the API server task.
pub mod backend;
/// What a service task is handed: the engine's service end, status, samples, events and the config.
pub mod handles;
/// The optional Foxglove live view (`[live]`): WebSocket channels and controller parameters.
pub mod live;
/// The optional Prometheus endpoint (`[metrics]`): status, RT histograms, events and reloads.
pub mod metrics;
/// Output files written without following links or clobbering (`tpgctl record`/`plot --out`).
pub mod outfile;
/// Recorded runs as MCAP or CSV: the streaming encoders (`RecordFormat`), the one reader, plotting.
pub mod recorder;
/// The `record` request: samples streamed to `telemetry.record_dir` and the client as they run.
pub mod recording;
/// Reload triggers (SIGHUP, API, debounced file watcher) and the reload plan (parse, validate, diff, build).
pub mod reload;
/// The reload worker: applies SIGHUP / API / file-change reloads one at a time.
pub mod reload_worker;
/// sd_notify READY / WATCHDOG / STATUS / STOPPING and the RT-heartbeat watchdog gate.
pub mod systemd;
/// The telemetry channels (topics, JSON messages, derived JSON Schemas) of the live view and MCAP.
pub mod telemetry;
