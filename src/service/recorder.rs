//! Recorded runs as MCAP (the telemetry channels of [`super::telemetry`], the default) or as CSV in the one sample schema ([`crate::control::record`], docs/recording.md):
//! one row per published RT cycle per finger. Encoded piece by piece as a recording runs
//! ([`RecordEncoder`], streamed by [`super::recording::stream`]) and read back by `tpgctl plot`
//! (and any spreadsheet or pandas). Unknown values (NaN: before
//! the first feedback, or no reference) are empty cells. The CSV itself is written and read by
//! [`crate::sim::record`], the figures drawn by [`crate::sim::plots`], as for the lab and the
//! demo.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use crate::control::record::{flag_value, state_code, SampleRecord, COLUMNS};
use crate::rt::channels::{CycleSample, EngineStatus};

use super::api::{Recording, FINGERS};
use super::telemetry;

/// The schema's column names, as a [`Recording`] carries them.
pub fn columns() -> Vec<String> {
    COLUMNS.iter().map(|s| s.to_string()).collect()
}

/// The rows of one RT sample: one [`SampleRecord`] per finger.
pub fn sample_records(s: &CycleSample) -> [SampleRecord; FINGERS] {
    std::array::from_fn(|i| {
        let f = &s.fingers[i];
        SampleRecord {
            cycle: s.cycle as f64,
            t_s: s.t_s,
            finger: i as f64,
            state: state_code(f.state),
            reference_mm: f.reference_mm,
            position_mm: f.position_mm,
            error_mm: f.error_mm,
            bound_mm: f.rho_mm,
            eps: f.eps,
            u_v: f.control_u_v,
            valve_v: f.u_v,
            pa_kpa: f.pa_kpa,
            pb_kpa: f.pb_kpa,
            violation: flag_value(f.violation),
            fresh: flag_value(f.fresh),
            wake_latency_us: s.wake_latency_ns as f64 / 1000.0,
            bound_prescribed_mm: f.rho_prescribed_mm,
            bound_exits: f64::from(f.bound_exits),
            bound_reopens: f64::from(f.bound_reopens),
            skipped_periods: s.missed_periods as f64,
            // Known only to whoever sees the stream of samples (`recording::Gaps`).
            lost_samples: 0.0,
        }
    })
}

/// What a recording's header says about it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordMeta {
    /// When it started, s since the Unix epoch.
    pub started_unix_s: f64,
    /// The length asked for, s.
    pub seconds: f64,
    /// The control period, µs.
    pub period_us: u64,
    /// One sample per this many periods (`telemetry.sample_decimation`).
    pub sample_decimation: u32,
}

/// How a recording ended, for its trailer.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordEnd {
    /// Rows written.
    pub rows: u64,
    /// Samples not in the recording.
    pub lost_samples: u64,
    /// Periods the RT loop skipped.
    pub skipped_periods: u64,
    /// Why it stopped before its time, if it did.
    pub stopped: Option<String>,
}

pub use super::api::RecordFormat;

/// A fresh encoder for `format`.
pub fn encoder(format: RecordFormat) -> Result<Box<dyn RecordEncoder>, RecorderError> {
    Ok(match format {
        RecordFormat::Mcap => Box::new(McapEncoder::new()?),
        RecordFormat::Csv => Box::new(CsvEncoder),
    })
}

/// Turns a recording into the bytes of its file, piece by piece, appending to `out`. What has
/// been appended after [`RecordEncoder::flush`] is a readable file up to there (whole CSV
/// lines; whole MCAP chunks), so a file cut off after any flushed piece reads back.
pub trait RecordEncoder: Send {
    /// What the file is: called once, first.
    fn header(&mut self, meta: &RecordMeta, out: &mut Vec<u8>) -> Result<(), RecorderError>;
    /// One published RT sample (one row or message per finger); `lost_samples` is the gap
    /// before it ([`super::recording::Gaps`]).
    fn sample(
        &mut self,
        s: &CycleSample,
        lost_samples: u64,
        out: &mut Vec<u8>,
    ) -> Result<(), RecorderError>;
    /// The engine's status at this moment (MCAP: the `/tpgd/rt` and `/tpgd/status` channels;
    /// CSV has no place for it).
    fn status(&mut self, _s: &EngineStatus, _out: &mut Vec<u8>) -> Result<(), RecorderError> {
        Ok(())
    }
    /// Ends a piece: everything appended so far is readable on its own.
    fn flush(&mut self, _out: &mut Vec<u8>) -> Result<(), RecorderError> {
        Ok(())
    }
    /// Called once, last (a file without it was cut off).
    fn trailer(&mut self, end: &RecordEnd, out: &mut Vec<u8>) -> Result<(), RecorderError>;
}

/// [`RecordFormat::Csv`].
#[derive(Debug, Clone, Copy, Default)]
pub struct CsvEncoder;

impl CsvEncoder {
    /// One row of the sample schema.
    pub fn row(&mut self, r: &SampleRecord, out: &mut Vec<u8>) {
        for (i, v) in r.values().iter().enumerate() {
            if i > 0 {
                out.push(b',');
            }
            if !v.is_nan() {
                let _ = write!(out, "{v}");
            }
        }
        out.push(b'\n');
    }
}

impl RecordEncoder for CsvEncoder {
    fn header(&mut self, m: &RecordMeta, out: &mut Vec<u8>) -> Result<(), RecorderError> {
        // Writes into a Vec cannot fail.
        let _ = writeln!(
            out,
            "# tpgd recording: the sample schema of docs/recording.md, one row per sample per \
             finger; lines starting with # are comments"
        );
        let _ = writeln!(
            out,
            "# started_unix_s = {:.3}, seconds = {}, period_us = {}, sample_decimation = {}",
            m.started_unix_s, m.seconds, m.period_us, m.sample_decimation
        );
        out.extend_from_slice(COLUMNS.join(",").as_bytes());
        out.push(b'\n');
        Ok(())
    }

    fn sample(
        &mut self,
        s: &CycleSample,
        lost_samples: u64,
        out: &mut Vec<u8>,
    ) -> Result<(), RecorderError> {
        for mut r in sample_records(s) {
            r.lost_samples = lost_samples as f64;
            self.row(&r, out);
        }
        Ok(())
    }

    fn trailer(&mut self, e: &RecordEnd, out: &mut Vec<u8>) -> Result<(), RecorderError> {
        let _ = write!(
            out,
            "# end: rows = {}, lost_samples = {}, skipped_periods = {}",
            e.rows, e.lost_samples, e.skipped_periods
        );
        if let Some(why) = &e.stopped {
            let _ = write!(out, ", stopped early: {why}");
        }
        out.push(b'\n');
        Ok(())
    }
}

/// The MCAP writer's output: the writer owns it, the encoder takes what it wrote after each
/// call (`Writer` has no accessor for its stream).
#[derive(Debug, Clone, Default)]
struct Pipe(Arc<Mutex<Vec<u8>>>);

impl Pipe {
    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<u8>> {
        // Only this encoder's thread ever holds it; a poisoned lock still holds whole bytes.
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Moves what was written into `out`.
    fn drain_into(&self, out: &mut Vec<u8>) {
        let mut buf = self.lock();
        out.extend_from_slice(&buf);
        buf.clear();
    }
}

impl Write for Pipe {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.lock().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Largest chunk (uncompressed), bytes: above it the writer closes the chunk by itself. The
/// recorder's flush ([`super::recording::FLUSH_INTERVAL`], 100 ms ≈ 140 KB of messages at
/// 1 kHz) normally closes it first.
pub const MCAP_CHUNK_BYTES: u64 = 256 * 1024;

/// Metadata record names in a recording (docs/recording.md, "MCAP").
pub const MCAP_META_RECORDING: &str = "tpgd.recording";
/// The metadata record written at the end (absent when the file was cut off).
pub const MCAP_META_END: &str = "tpgd.recording_end";

/// [`RecordFormat::Mcap`]: one [`mcap::Writer`] writing a stream (no seeking: each chunk is
/// built in memory and written whole when it closes), chunks closed at each flush so the file
/// is readable up to the last one by a reader of summary-less files.
pub struct McapEncoder {
    writer: mcap::Writer<mcap::write::NoSeek<Pipe>>,
    pipe: Pipe,
    /// Channel ids, in [`telemetry::ChannelKind::ALL`] order.
    channels: [u16; telemetry::ChannelKind::ALL.len()],
    sequence: [u32; telemetry::ChannelKind::ALL.len()],
    json: telemetry::Encoder,
    /// Unix time of the recording's start, ns, and the control time then (the first sample's).
    start_unix_ns: u64,
    start_t_s: Option<f64>,
}

impl std::fmt::Debug for McapEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapEncoder")
            .field("channels", &self.channels)
            .field("sequence", &self.sequence)
            .finish_non_exhaustive()
    }
}

fn mcap_error(e: mcap::McapError) -> RecorderError {
    RecorderError::Mcap(e.to_string())
}

impl McapEncoder {
    /// A writer with the telemetry channels registered (their records go out with the first
    /// chunk).
    pub fn new() -> Result<Self, RecorderError> {
        let pipe = Pipe::default();
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("tpgd ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            // zstd level 1: its encoder state is the per-recording memory that counts with 16
            // recordings at once (docs/recording.md "Memory").
            .compression_level(1)
            // No worker threads: a recording is a few hundred kB/s, and a 2-core box with an RT
            // CPU has none to spare.
            .compression_threads(0)
            .chunk_size(Some(MCAP_CHUNK_BYTES))
            .disable_seeking(true)
            .create(mcap::write::NoSeek::new(pipe.clone()))
            .map_err(mcap_error)?;
        let mut channels = [0u16; telemetry::ChannelKind::ALL.len()];
        for (id, kind) in channels.iter_mut().zip(telemetry::ChannelKind::ALL) {
            let schema = kind.schema().as_value().to_string();
            let schema_id = writer
                .add_schema(
                    kind.schema_name(),
                    telemetry::SCHEMA_ENCODING,
                    schema.as_bytes(),
                )
                .map_err(mcap_error)?;
            *id = writer
                .add_channel(
                    schema_id,
                    kind.topic(),
                    telemetry::MESSAGE_ENCODING,
                    &BTreeMap::new(),
                )
                .map_err(mcap_error)?;
        }
        Ok(Self {
            writer,
            pipe,
            channels,
            sequence: [0; telemetry::ChannelKind::ALL.len()],
            json: telemetry::Encoder::new(),
            start_unix_ns: 0,
            start_t_s: None,
        })
    }

    /// The log time of control time `t_s`: the recording's start on the Unix clock plus the
    /// control time since its first sample (monotonic, like the control clock).
    fn log_time_ns(&mut self, t_s: f64) -> u64 {
        let t0 = *self.start_t_s.get_or_insert(t_s);
        let since_ns = ((t_s - t0).max(0.0) * 1e9).round() as u64;
        self.start_unix_ns.saturating_add(since_ns)
    }

    fn write(
        &mut self,
        slot: usize,
        log_time: u64,
        msg: &impl Serialize,
    ) -> Result<(), RecorderError> {
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[slot],
            sequence: self.sequence[slot],
            log_time,
            publish_time: log_time,
        };
        self.sequence[slot] = self.sequence[slot].wrapping_add(1);
        let data = self.json.encode(msg);
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(mcap_error)
    }

    fn slot(kind: telemetry::ChannelKind) -> usize {
        telemetry::ChannelKind::ALL
            .iter()
            .position(|k| *k == kind)
            .unwrap_or(0)
    }
}

impl RecordEncoder for McapEncoder {
    fn header(&mut self, m: &RecordMeta, out: &mut Vec<u8>) -> Result<(), RecorderError> {
        self.start_unix_ns = (m.started_unix_s.max(0.0) * 1e9) as u64;
        let metadata = [
            ("started_unix_s", format!("{:.3}", m.started_unix_s)),
            ("seconds", m.seconds.to_string()),
            ("period_us", m.period_us.to_string()),
            ("sample_decimation", m.sample_decimation.to_string()),
            (
                "schema",
                "docs/recording.md: one message per sample per finger on /tpgd/finger/<i>".into(),
            ),
        ];
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: MCAP_META_RECORDING.into(),
                metadata: metadata
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect(),
            })
            .map_err(mcap_error)?;
        self.pipe.drain_into(out);
        Ok(())
    }

    fn sample(
        &mut self,
        s: &CycleSample,
        lost_samples: u64,
        out: &mut Vec<u8>,
    ) -> Result<(), RecorderError> {
        let t = self.log_time_ns(s.t_s);
        for i in 0..FINGERS {
            let msg = telemetry::FingerMessage::new(s, i, lost_samples);
            self.write(Self::slot(telemetry::ChannelKind::Finger(i)), t, &msg)?;
        }
        // A chunk the writer closed by itself (over MCAP_CHUNK_BYTES).
        self.pipe.drain_into(out);
        Ok(())
    }

    fn status(&mut self, s: &EngineStatus, out: &mut Vec<u8>) -> Result<(), RecorderError> {
        let t = self.log_time_ns(s.t_s);
        self.write(
            Self::slot(telemetry::ChannelKind::Rt),
            t,
            &telemetry::RtMessage::new(s),
        )?;
        self.write(
            Self::slot(telemetry::ChannelKind::Status),
            t,
            &telemetry::StatusMessage::new(s),
        )?;
        self.pipe.drain_into(out);
        Ok(())
    }

    fn flush(&mut self, out: &mut Vec<u8>) -> Result<(), RecorderError> {
        self.writer.flush().map_err(mcap_error)?;
        self.pipe.drain_into(out);
        Ok(())
    }

    fn trailer(&mut self, e: &RecordEnd, out: &mut Vec<u8>) -> Result<(), RecorderError> {
        let mut metadata = BTreeMap::from([
            ("rows".to_string(), e.rows.to_string()),
            ("lost_samples".to_string(), e.lost_samples.to_string()),
            ("skipped_periods".to_string(), e.skipped_periods.to_string()),
        ]);
        if let Some(why) = &e.stopped {
            metadata.insert("stopped_early".into(), why.clone());
        }
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: MCAP_META_END.into(),
                metadata,
            })
            .map_err(mcap_error)?;
        self.writer.finish().map_err(mcap_error)?;
        self.pipe.drain_into(out);
        Ok(())
    }
}

/// A record as a [`Recording`] row under [`columns`] (NaN becomes `None`).
pub fn record_row(r: &SampleRecord) -> Vec<Option<f64>> {
    r.values()
        .iter()
        .map(|v| (!v.is_nan()).then_some(*v))
        .collect()
}

/// The records of a [`Recording`], matched by column name (`what` names it in errors).
pub fn records(rec: &Recording, what: &Path) -> Result<Vec<SampleRecord>, RecorderError> {
    if let Some(c) = rec.columns.iter().find(|c| !COLUMNS.contains(&c.as_str())) {
        return Err(RecorderError::Record {
            path: what.to_path_buf(),
            source: crate::sim::record::RecordError::UnknownColumn { column: c.clone() },
        });
    }
    rec.rows
        .iter()
        .enumerate()
        .map(|(i, row)| {
            if row.len() != rec.columns.len() {
                return Err(RecorderError::Width {
                    what: what.display().to_string(),
                    row: i,
                    got: row.len(),
                    want: rec.columns.len(),
                });
            }
            let mut r = SampleRecord::UNKNOWN;
            for (c, v) in rec.columns.iter().zip(row) {
                r.set(c, v.unwrap_or(f64::NAN));
            }
            Ok(r)
        })
        .collect()
}

/// Why a recording could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// Opening or creating the file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The output file could not be created or put in place.
    #[error(transparent)]
    Output(#[from] crate::service::outfile::OutputError),
    /// The CSV (syntax, an unknown column, a cell that is not a number; the message names the
    /// line and the column).
    #[error("{path}: {source}")]
    Record {
        /// The file.
        path: PathBuf,
        /// What the reader or writer said.
        #[source]
        source: crate::sim::record::RecordError,
    },
    /// The MCAP writer refused (an internal limit; its message).
    #[error("writing the MCAP recording: {0}")]
    Mcap(String),
    /// An MCAP file that does not read (not MCAP, damaged, or not a tpgd recording).
    #[error("{path}: {message}")]
    McapRead {
        /// The file.
        path: PathBuf,
        /// What is wrong, and where.
        message: String,
    },
    /// The rows' width does not match the header.
    #[error("{what}: row {row} has {got} values, the header has {want}")]
    Width {
        /// Where.
        what: String,
        /// 0-based row.
        row: usize,
        /// Values in the row.
        got: usize,
        /// Columns.
        want: usize,
    },
}

/// Writes `rec` as CSV to `out` (`what` names it in errors).
pub fn write_csv<W: Write>(rec: &Recording, out: W, what: &Path) -> Result<(), RecorderError> {
    let rows = records(rec, what)?;
    crate::sim::record::write_csv(out, &rows).map_err(|source| RecorderError::Record {
        path: what.to_path_buf(),
        source,
    })
}

/// Writes `rec` to the file `path` safely ([`crate::service::outfile`]: never through a
/// symlink; an existing file only with `force`).
pub fn write_file(rec: &Recording, path: &Path, force: bool) -> Result<(), RecorderError> {
    let mut f = crate::service::outfile::OutputFile::create(path, force)?;
    write_csv(rec, std::io::BufWriter::new(&mut f), path)?;
    Ok(f.commit()?)
}

/// Reads a CSV in the sample schema (written by [`write_csv`], the lab or the demo).
pub fn read_csv<R: Read>(input: R, what: &Path) -> Result<Recording, RecorderError> {
    let rows = crate::sim::record::read_csv(input).map_err(|source| RecorderError::Record {
        path: what.to_path_buf(),
        source,
    })?;
    Ok(Recording {
        columns: columns(),
        rows: rows.iter().map(record_row).collect(),
        dropped: 0,
    })
}

/// The magic bytes an MCAP file starts with (the MCAP specification, "Magic").
pub const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The format of a recording's bytes: MCAP by its magic bytes, else CSV.
pub fn detect_format(bytes: &[u8]) -> RecordFormat {
    if bytes.starts_with(MCAP_MAGIC) {
        RecordFormat::Mcap
    } else {
        RecordFormat::Csv
    }
}

/// Reads an MCAP recording (written by [`McapEncoder`]) into the sample schema: each message on
/// a `/tpgd/finger/<i>` channel is one row, in file order; other channels are skipped. A file
/// cut off (the daemon killed mid-record: no summary, the last chunk incomplete) reads up to its
/// last whole chunk, like a standard reader's recovery mode.
pub fn read_mcap(bytes: &[u8], what: &Path) -> Result<Recording, RecorderError> {
    let err = |message: String| RecorderError::McapRead {
        path: what.to_path_buf(),
        message,
    };
    if !bytes.starts_with(MCAP_MAGIC) {
        return Err(err(
            "not an MCAP file (no MCAP magic bytes at the start)".into()
        ));
    }
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| err(e.to_string()))?;
    let mut rows = Vec::new();
    let mut finger_channels = 0usize;
    let mut seen = std::collections::BTreeSet::new();
    for m in stream {
        let m = match m {
            Ok(m) => m,
            // Cut off mid-record or mid-chunk: what came before stands.
            Err(mcap::McapError::UnexpectedEof) => break,
            Err(e) => return Err(err(format!("after {} finger messages: {e}", rows.len()))),
        };
        let Some(telemetry::ChannelKind::Finger(_)) =
            telemetry::ChannelKind::from_topic(&m.channel.topic)
        else {
            continue;
        };
        if seen.insert(m.channel.id) {
            finger_channels += 1;
            if m.channel.message_encoding != telemetry::MESSAGE_ENCODING {
                return Err(err(format!(
                    "channel {}: message encoding {:?}, expected {:?}",
                    m.channel.topic,
                    m.channel.message_encoding,
                    telemetry::MESSAGE_ENCODING
                )));
            }
        }
        let msg: telemetry::FingerMessage = serde_json::from_slice(&m.data).map_err(|e| {
            err(format!(
                "channel {}, message {}: not a {} message: {e}",
                m.channel.topic,
                m.sequence,
                telemetry::FINGER_SCHEMA
            ))
        })?;
        rows.push(record_row(&msg.record()));
    }
    if finger_channels == 0 && rows.is_empty() {
        return Err(err(format!(
            "no message on any {} channel: not a tpgd recording, or cut off before its first \
             chunk",
            telemetry::FINGER_TOPICS.join(", ")
        )));
    }
    Ok(Recording {
        columns: columns(),
        rows,
        dropped: 0,
    })
}

/// Reads the recording `bytes` in either format ([`detect_format`]).
pub fn read_bytes(bytes: &[u8], what: &Path) -> Result<Recording, RecorderError> {
    match detect_format(bytes) {
        RecordFormat::Mcap => read_mcap(bytes, what),
        RecordFormat::Csv => read_csv(bytes, what),
    }
}

/// Reads the file `path`, MCAP or CSV (told apart by the MCAP magic bytes): the one reader of
/// recordings (`tpgctl plot`, the tests).
pub fn read_file(path: &Path) -> Result<Recording, RecorderError> {
    let bytes = std::fs::read(path).map_err(|source| RecorderError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_bytes(&bytes, path)
}

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The recording lacks a column the plot needs.
    #[error("the recording has no column {0:?} (was it written by `tpgctl record`?)")]
    MissingColumn(String),
    /// The recording has no rows.
    #[error("the recording is empty")]
    Empty,
    /// The PNG file could not be created or put in place.
    #[error(transparent)]
    Output(#[from] crate::service::outfile::OutputError),
    /// plotters failed (file not writable, ...).
    #[error("{path}: {message}")]
    Draw {
        /// The PNG.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
}

/// Draws `rec` into the PNG `out` with the shared [`crate::sim::plots::overview`]: one row per
/// finger found in the recording (position with the reference and the band reference ± bound;
/// valve setpoint; chamber pressures).
///
/// Written safely ([`crate::service::outfile`]): never through a symlink; an existing file
/// only with `force`.
pub fn plot_png(rec: &Recording, out: &Path, force: bool) -> Result<(), PlotError> {
    if !rec.columns.iter().any(|c| c == "t_s") {
        return Err(PlotError::MissingColumn("t_s".into()));
    }
    let all = records(rec, out).map_err(|e| PlotError::Draw {
        path: out.to_path_buf(),
        message: e.to_string(),
    })?;
    if all.is_empty() {
        return Err(PlotError::Empty);
    }
    let per_finger: Vec<(String, Vec<SampleRecord>)> = (0..FINGERS)
        .map(|i| {
            (
                format!("finger {i}"),
                crate::sim::record::finger_records(&all, i),
            )
        })
        .filter(|(_, r)| !r.is_empty())
        .collect();
    if per_finger.is_empty() {
        return Err(PlotError::MissingColumn("finger".into()));
    }
    let runs: Vec<crate::sim::plots::PlotRun<'_>> = per_finger
        .iter()
        .map(|(label, records)| crate::sim::plots::PlotRun {
            label,
            kind: None,
            records,
            metrics: None,
        })
        .collect();
    let title = out
        .file_stem()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
    let px = crate::sim::plots::overview(out, &title, &runs).map_err(|e| PlotError::Draw {
        path: e.path,
        message: e.message,
    })?;
    let draw_err = |e: String| PlotError::Draw {
        path: out.to_path_buf(),
        message: e,
    };
    // Encoded here rather than by plotters, which would open `out` by name and follow a link.
    let mut file = crate::service::outfile::OutputFile::create(out, force)?;
    let mut buf = std::io::BufWriter::new(&mut file);
    let mut enc = png::Encoder::new(&mut buf, px.width, px.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .and_then(|mut w| {
            w.write_image_data(&px.rgb)?;
            w.finish()
        })
        .map_err(|e| draw_err(e.to_string()))?;
    buf.flush().map_err(|e| draw_err(e.to_string()))?;
    drop(buf);
    Ok(file.commit()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::finger::FingerState;
    use crate::rt::channels::FingerSample;

    fn sample(cycle: u64) -> CycleSample {
        let mut s = CycleSample {
            cycle,
            t_s: cycle as f64 * 1e-3,
            wake_latency_ns: 12_500,
            missed_periods: 0,
            fingers: [FingerSample::default(); FINGERS],
        };
        s.fingers[1].state = FingerState::Tracking;
        s.fingers[1].position_mm = 30.5;
        s.fingers[1].reference_mm = f64::NAN;
        s.fingers[1].u_v = 5.2;
        s.fingers[1].fresh = true;
        s
    }

    fn recording() -> Recording {
        Recording {
            columns: columns(),
            rows: (0..5)
                .flat_map(|c| sample_records(&sample(c)))
                .map(|r| record_row(&r))
                .collect(),
            dropped: 0,
        }
    }

    #[test]
    fn a_sample_is_one_row_per_finger_in_the_schema() {
        let r = sample_records(&sample(7));
        assert_eq!(r.map(|r| r.finger), [0.0, 1.0, 2.0]);
        let f = &r[1];
        assert_eq!((f.cycle, f.wake_latency_us), (7.0, 12.5));
        assert_eq!(
            (f.state, f.position_mm, f.valve_v, f.fresh),
            (1.0, 30.5, 5.2, 1.0)
        );
        assert!(f.reference_mm.is_nan());
        let row = record_row(f);
        assert_eq!(row.len(), COLUMNS.len());
        let k = |c: &str| COLUMNS.iter().position(|x| *x == c).unwrap();
        assert_eq!(row[k("reference_mm")], None);
        assert_eq!(row[k("valve_v")], Some(5.2));
    }

    #[test]
    fn csv_round_trips_with_empty_cells_for_unknown_values() {
        let rec = recording();
        let mut buf = Vec::new();
        write_csv(&rec, &mut buf, Path::new("mem")).unwrap();
        let text = String::from_utf8(buf.clone()).unwrap();
        assert!(
            text.starts_with("cycle,t_s,finger,state,reference_mm"),
            "{text}"
        );
        // Finger 1 has no reference: an empty cell.
        assert!(text.lines().nth(2).unwrap().contains(",,"), "{text}");
        let back = read_csv(&buf[..], Path::new("mem")).unwrap();
        assert_eq!(back, rec);
    }

    fn meta() -> RecordMeta {
        RecordMeta {
            started_unix_s: 1.5e9,
            seconds: 2.0,
            period_us: 1000,
            sample_decimation: 1,
        }
    }

    fn end(rows: u64) -> RecordEnd {
        RecordEnd {
            rows,
            lost_samples: 0,
            skipped_periods: 40,
            stopped: None,
        }
    }

    #[test]
    fn the_csv_encoder_writes_what_the_reader_reads_with_header_and_trailer() {
        let mut enc = encoder(RecordFormat::Csv).unwrap();
        let mut out = Vec::new();
        enc.header(&meta(), &mut out).unwrap();
        let mut s = sample(3);
        s.missed_periods = 40;
        let rows = sample_records(&s);
        enc.sample(&s, 0, &mut out).unwrap();
        enc.flush(&mut out).unwrap();
        let text = String::from_utf8(out.clone()).unwrap();
        assert!(text.starts_with("# tpgd recording"), "{text}");
        assert!(text.contains("period_us = 1000"), "{text}");
        // Cut off here (no trailer): still readable.
        let back = read_csv(text.as_bytes(), Path::new("cut.csv")).unwrap();
        assert_eq!(records(&back, Path::new("cut.csv")).unwrap(), rows);
        assert_eq!(rows[0].skipped_periods, 40.0);
        enc.trailer(&end(3), &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(text.ends_with("# end: rows = 3, lost_samples = 0, skipped_periods = 40\n"));
        let back = read_bytes(text.as_bytes(), Path::new("whole.csv")).unwrap();
        assert_eq!(back.rows.len(), 3);
    }

    fn status() -> EngineStatus {
        let mut st = EngineStatus {
            cycles: 12,
            t_s: 0.012,
            ..EngineStatus::default()
        };
        st.fingers[1].state = FingerState::Tracking;
        st.rt.overruns = 1;
        st
    }

    /// An MCAP recording of `n` samples in pieces of `per_piece` samples (one flush each, with
    /// the status), and the pieces' ends.
    fn mcap_pieces(n: u64, per_piece: u64, trailer: bool) -> (Vec<u8>, Vec<usize>) {
        let mut enc = encoder(RecordFormat::Mcap).unwrap();
        let mut out = Vec::new();
        let mut ends = Vec::new();
        enc.header(&meta(), &mut out).unwrap();
        for c in 0..n {
            enc.sample(&sample(c), c % 2, &mut out).unwrap();
            if c % per_piece == per_piece - 1 {
                enc.status(&status(), &mut out).unwrap();
                enc.flush(&mut out).unwrap();
                ends.push(out.len());
            }
        }
        if trailer {
            enc.trailer(&end(n * 3), &mut out).unwrap();
        }
        (out, ends)
    }

    #[test]
    fn mcap_round_trips_with_every_channel_and_its_derived_schema() {
        let (bytes, _) = mcap_pieces(50, 10, true);
        assert_eq!(detect_format(&bytes), RecordFormat::Mcap);
        // The standard reader: summary, channels, schemas, one message per sample per finger.
        let summary = mcap::Summary::read(&bytes)
            .unwrap()
            .expect("a finished file has a summary");
        let topics: Vec<&str> = summary
            .channels
            .values()
            .map(|c| c.topic.as_str())
            .collect();
        for ch in telemetry::channels() {
            assert!(
                topics.contains(&ch.topic),
                "{} missing: {topics:?}",
                ch.topic
            );
            let c = summary
                .channels
                .values()
                .find(|c| c.topic == ch.topic)
                .unwrap();
            assert_eq!(c.message_encoding, "json");
            let schema = c.schema.as_ref().unwrap();
            assert_eq!(
                (schema.name.as_str(), schema.encoding.as_str()),
                (ch.schema_name, "jsonschema")
            );
            assert_eq!(&schema.data[..], ch.schema.as_bytes());
        }
        let stats = summary.stats.as_ref().unwrap();
        let count = |topic: &str| {
            let id = summary
                .channels
                .values()
                .find(|c| c.topic == topic)
                .unwrap()
                .id;
            stats.channel_message_counts[&id]
        };
        for t in telemetry::FINGER_TOPICS {
            assert_eq!(count(t), 50, "{t}");
        }
        assert_eq!((count("/tpgd/rt"), count("/tpgd/status")), (5, 5));
        let messages: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(messages.len(), 3 * 50 + 2 * 5);
        // Log times: the start on the Unix clock plus the control time, 1 ms apart.
        let f0: Vec<u64> = messages
            .iter()
            .filter(|m| m.channel.topic == "/tpgd/finger/0")
            .map(|m| m.log_time)
            .collect();
        assert_eq!(f0[0], 1_500_000_000_000_000_000);
        assert_eq!(f0[1] - f0[0], 1_000_000);
        let st: telemetry::StatusMessage = serde_json::from_slice(
            &messages
                .iter()
                .find(|m| m.channel.topic == "/tpgd/status")
                .unwrap()
                .data,
        )
        .unwrap();
        assert_eq!(st.fingers[1].mode, telemetry::Mode::Tracking);
        // The header and trailer as metadata records.
        let meta_names: Vec<String> = mcap::read::LinearReader::new(&bytes)
            .unwrap()
            .filter_map(|r| match r.unwrap() {
                mcap::records::Record::Metadata(m) => Some(m.name),
                _ => None,
            })
            .collect();
        assert_eq!(meta_names, [MCAP_META_RECORDING, MCAP_META_END]);

        // Read back into the sample schema: the same rows as the CSV of the same samples.
        let rec = read_bytes(&bytes, Path::new("r.mcap")).unwrap();
        let want: Vec<_> = (0..50)
            .flat_map(|c| {
                sample_records(&sample(c)).map(|mut r| {
                    r.lost_samples = (c % 2) as f64;
                    r
                })
            })
            .map(|r| record_row(&r))
            .collect();
        assert_eq!(rec.rows, want);
        assert_eq!(rec.columns, columns());
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("r.mcap");
        std::fs::write(&file, &bytes).unwrap();
        let png = dir.path().join("r.png");
        plot_png(&read_file(&file).unwrap(), &png, false).unwrap();
        assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    }

    #[test]
    fn an_mcap_cut_anywhere_reads_up_to_its_last_whole_piece() {
        let (bytes, ends) = mcap_pieces(40, 10, false);
        assert_eq!(ends.len(), 4);
        // Every whole piece is readable, with its samples.
        for (k, &end) in ends.iter().enumerate() {
            let rec = read_mcap(&bytes[..end], Path::new("cut.mcap")).unwrap();
            assert_eq!(rec.rows.len(), 3 * 10 * (k + 1), "cut after piece {k}");
        }
        // A cut inside a piece's chunk: the pieces before it; a cut in the message indexes
        // after a whole chunk: that chunk too.
        for cut in ends[1] + 1..ends[2] {
            let rows = read_mcap(&bytes[..cut], Path::new("cut.mcap"))
                .unwrap()
                .rows
                .len();
            assert!(
                rows == 3 * 20 || rows == 3 * 30,
                "cut at {cut}: {rows} rows"
            );
            if cut < ends[1] + 40 {
                assert_eq!(rows, 3 * 20, "cut at {cut} in the chunk's header");
            }
        }
        assert_eq!(
            read_mcap(&bytes[..ends[2] - 1], Path::new("c"))
                .unwrap()
                .rows
                .len(),
            90
        );
        // Cut inside the first piece: nothing to read, and it says so.
        let e = read_mcap(&bytes[..ends[0] / 2], Path::new("early.mcap")).unwrap_err();
        assert!(
            e.to_string().contains("early.mcap") && e.to_string().contains("/tpgd/finger/0"),
            "{e}"
        );
    }

    #[test]
    fn files_that_are_not_tpgd_recordings_are_named() {
        let e = read_mcap(b"cycle,t_s\n", Path::new("a.csv")).unwrap_err();
        assert!(
            e.to_string().contains("a.csv") && e.to_string().contains("magic"),
            "{e}"
        );
        let mut junk = MCAP_MAGIC.to_vec();
        junk.extend_from_slice(&[0x02, 0xff, 0xff, 0xff, 0xff, 0, 0, 0, 0, 1, 2, 3]);
        let e = read_bytes(&junk, Path::new("junk.mcap")).unwrap_err();
        assert!(e.to_string().contains("junk.mcap"), "{e}");
        // An MCAP with a finger topic whose messages are not finger samples.
        let mut w = mcap::WriteOptions::new()
            .create(std::io::Cursor::new(Vec::new()))
            .unwrap();
        let ch = w
            .add_channel(0, "/tpgd/finger/1", "json", &BTreeMap::new())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: 7,
                log_time: 0,
                publish_time: 0,
            },
            br#"{"position":3}"#,
        )
        .unwrap();
        w.finish().unwrap();
        let bytes = w.into_inner().into_inner();
        let e = read_bytes(&bytes, Path::new("other.mcap")).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("other.mcap")
                && text.contains("/tpgd/finger/1")
                && text.contains("message 7"),
            "{text}"
        );
    }

    #[test]
    fn bad_cells_columns_and_widths_are_named() {
        let e = read_csv(&b"t_s,position_mm\n1,x\n"[..], Path::new("run.csv")).unwrap_err();
        assert!(e.to_string().contains("run.csv") && e.to_string().contains("\"position_mm\""));
        let e = read_csv(&b"t_s,f0_reference_mm\n1,2\n"[..], Path::new("old.csv")).unwrap_err();
        assert!(e.to_string().contains("\"f0_reference_mm\""), "{e}");
        let mut rec = recording();
        rec.rows[2].pop();
        let e = write_csv(&rec, Vec::new(), Path::new("out.csv")).unwrap_err();
        assert!(e.to_string().contains("row 2"), "{e}");
    }
}

#[cfg(test)]
mod plot_tests {
    use super::*;

    #[test]
    fn plot_writes_a_png_and_names_missing_columns() {
        let columns = columns();
        let k = |c: &str| columns.iter().position(|x| x == c).unwrap();
        let rows = (0..600)
            .map(|i| {
                let mut r: Vec<Option<f64>> = vec![None; columns.len()];
                r[k("t_s")] = Some((i / 3) as f64 * 0.001);
                r[k("finger")] = Some((i % 3) as f64);
                r[k("position_mm")] = Some((i as f64 * 0.05).sin());
                r[k("valve_v")] = Some(5.0 + (i as f64 * 0.1).cos());
                r
            })
            .collect();
        let rec = Recording {
            columns: columns.clone(),
            rows,
            dropped: 0,
        };
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("p.png");
        plot_png(&rec, &out, false).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let mut bad = rec.clone();
        bad.columns[1] = "time".into();
        let e = plot_png(&bad, &out, true).unwrap_err();
        assert!(e.to_string().contains("t_s"), "{e}");
    }
}
