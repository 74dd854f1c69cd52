//! Recording for the operator API's `record` request: per-cycle samples written as they arrive,
//! to a file in `telemetry.record_dir` and to the requesting client ([`stream`]; the format is
//! [`super::recorder`]'s).
//!
//! The daemon's service loop drains the RT→service queues on a timer (`telemetry.drain_period_ms`,
//! never a blocking `recv` on a queue the RT thread sends into), logs the events through
//! `tracing` and fans the sample batches out on a broadcast channel
//! (`ServiceHandles::subscribe_samples`). A recorder here is one such subscriber: it only ever
//! waits on the broadcast channel (fed by the service loop, not by the RT thread), so a slow
//! recorder can lose batches but never slows the loop. What it loses, and the periods the RT
//! loop skipped, are marked on the next row ([`Gaps`], the `lost_samples` and `skipped_periods`
//! columns).
//!
//! Memory is bounded whatever the length: a recorder holds at most [`FLUSH_BYTES`] of text (or
//! [`FLUSH_INTERVAL`] of rows) before it writes them out, plus what waits for a slow client
//! (a few such pieces, `api::RECORD_DATA_QUEUE`); at most [`MAX_RECORDINGS`] run at once.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{broadcast, mpsc, OwnedSemaphorePermit, Semaphore};

use super::api::{ApiError, ErrorKind, RecordSummary, FINGERS};
use super::recorder::{record_row, sample_records, RecordEnd, RecordFormat, RecordMeta};
use crate::rt::channels::{CycleSample, EngineStatus};

/// Recordings that may run at once; one more is answered `busy`.
pub const MAX_RECORDINGS: usize = 16;

/// Longest time rows wait in memory before they are written to the file and sent: a daemon
/// killed at any moment leaves a file that reads up to at most this long before (plus one
/// drain period).
pub const FLUSH_INTERVAL: Duration = Duration::from_millis(100);

/// Most text held before it is written out, whatever the time.
pub const FLUSH_BYTES: usize = 64 * 1024;

/// The rows of one sample under [`super::recorder::columns`]: one per finger, in the sample schema
/// (docs/recording.md). NaN (unknown) becomes `None`.
pub fn sample_rows(s: &CycleSample) -> impl Iterator<Item = Vec<Option<f64>>> {
    sample_records(s).into_iter().map(|r| record_row(&r))
}

/// The cap on concurrent recordings ([`MAX_RECORDINGS`]).
#[derive(Debug, Clone)]
pub struct RecordSlots(Arc<Semaphore>, usize);

impl RecordSlots {
    /// `n` slots.
    pub fn new(n: usize) -> Self {
        Self(Arc::new(Semaphore::new(n)), n)
    }

    /// A slot for one recording (held until dropped), or `busy`.
    pub fn take(&self) -> Result<OwnedSemaphorePermit, ApiError> {
        self.0.clone().try_acquire_owned().map_err(|_| {
            ApiError::new(
                ErrorKind::Busy,
                format!(
                    "record: {} recordings are running, the most at once; try again when one \
                     ends",
                    self.1
                ),
            )
        })
    }
}

impl Default for RecordSlots {
    fn default() -> Self {
        Self::new(MAX_RECORDINGS)
    }
}

/// Counts the samples missing from a stream from the gaps in their cycle numbers: the RT loop
/// numbers every cycle it runs and publishes one in `decimation`, so any other step means
/// samples were lost (the RT queue was full, or this recorder lagged behind the broadcast).
#[derive(Debug, Clone, Copy)]
pub struct Gaps {
    decimation: u64,
    next: Option<u64>,
}

impl Gaps {
    /// For samples published every `decimation` cycles.
    pub fn new(decimation: u32) -> Self {
        Self {
            decimation: u64::from(decimation.max(1)),
            next: None,
        }
    }

    /// Samples lost just before the one of `cycle`.
    pub fn lost_before(&mut self, cycle: u64) -> u64 {
        let lost = match self.next {
            Some(n) if cycle > n => (cycle - n) / self.decimation,
            _ => 0,
        };
        self.next = Some(cycle.saturating_add(self.decimation));
        lost
    }
}

/// A file a recording can be written to and made durable.
pub trait RecordSink: Write + Send {
    /// Data to stable storage (at the end of a recording).
    fn sync(&mut self) -> std::io::Result<()>;
}

impl RecordSink for std::fs::File {
    fn sync(&mut self) -> std::io::Result<()> {
        self.sync_data()
    }
}

/// The daemon's copy of a recording: where, and the open file.
#[derive(Debug)]
pub struct RecordFile<W> {
    /// The file's path.
    pub path: PathBuf,
    /// The file.
    pub file: W,
}

fn dir_error(dir: &Path, what: String, e: std::io::Error) -> ApiError {
    ApiError::new(
        ErrorKind::Unavailable,
        format!(
            "telemetry.record_dir = {:?}: {what}: {e} (create it writable for tpgd, set another \
             directory, or \"\" to keep no copy on the daemon's side)",
            dir.display().to_string()
        ),
    )
}

/// A new file for a recording in `dir` (created if missing, but not its parents, mode 0750),
/// named `record-<UTC date and time>-<n>.<ext>`; created with `O_EXCL | O_NOFOLLOW`, so nothing
/// that exists is ever opened. Errors name `telemetry.record_dir`.
pub fn create_file(
    dir: &Path,
    format: RecordFormat,
    now_unix_s: u64,
) -> Result<RecordFile<std::fs::File>, ApiError> {
    use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
    static SEQ: AtomicU64 = AtomicU64::new(1);
    match std::fs::DirBuilder::new().mode(0o750).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(dir_error(dir, "creating the directory".into(), e)),
    }
    let stamp = utc_stamp(now_unix_s);
    loop {
        let n = SEQ.fetch_add(1, Ordering::Relaxed);
        let name = format!("record-{stamp}-{n}.{}", format.extension());
        let path = dir.join(&name);
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o640)
            .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
            .open(&path)
        {
            Ok(file) => return Ok(RecordFile { path, file }),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(dir_error(dir, format!("creating {name}"), e)),
        }
    }
}

/// `YYYYMMDDTHHMMSSZ` of a Unix time (the civil calendar from days since 1970-01-01).
fn utc_stamp(unix_s: u64) -> String {
    let (days, secs) = (unix_s / 86_400, unix_s % 86_400);
    // Days to a proleptic Gregorian date, by 400-year eras of 146 097 days starting 0000-03-01.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        secs / 3600,
        secs % 3600 / 60,
        secs % 60
    )
}

/// Records the samples published during `duration` from `rx` (subscribed *before* the call, so
/// nothing between the request and the first batch is lost): encodes them in `format`, writes
/// the bytes to `file` and sends them to `client` every [`FLUSH_INTERVAL`] or [`FLUSH_BYTES`],
/// whichever comes first, always whole rows (CSV) or chunks (MCAP). At each flush `status`
/// gives the engine's status for the formats that record it (MCAP's `/tpgd/rt` and
/// `/tpgd/status`). A client that left (`client` closed) is no longer sent anything; with no
/// file either, the recording stops. A file that cannot be written (disk full) ends the
/// recording with an error naming it; what was written stays readable.
pub async fn stream<W: RecordSink>(
    mut rx: broadcast::Receiver<Arc<Vec<CycleSample>>>,
    duration: Duration,
    meta: RecordMeta,
    format: RecordFormat,
    mut file: Option<RecordFile<W>>,
    mut client: Option<mpsc::Sender<Vec<u8>>>,
    mut status: impl FnMut() -> Option<EngineStatus> + Send,
) -> Result<RecordSummary, ApiError> {
    let encode_error = |e: super::recorder::RecorderError| {
        ApiError::new(ErrorKind::Unavailable, format!("record: {e}"))
    };
    let mut enc = super::recorder::encoder(format).map_err(encode_error)?;
    let mut gaps = Gaps::new(meta.sample_decimation);
    let mut end = RecordEnd {
        rows: 0,
        lost_samples: 0,
        skipped_periods: 0,
        stopped: None,
    };
    let mut out = Vec::with_capacity(FLUSH_BYTES + 4096);
    enc.header(&meta, &mut out).map_err(encode_error)?;
    let deadline = tokio::time::Instant::now() + duration;
    let mut last_flush = tokio::time::Instant::now();
    let mut finished = false;
    loop {
        match tokio::time::timeout_at(deadline, rx.recv()).await {
            Err(_) => finished = true,
            Ok(Ok(batch)) => {
                for s in batch.iter() {
                    let lost = gaps.lost_before(s.cycle);
                    end.lost_samples += lost;
                    end.skipped_periods += s.missed_periods;
                    enc.sample(s, lost, &mut out).map_err(encode_error)?;
                    end.rows += FINGERS as u64;
                }
            }
            // Lost batches show as a gap in the cycle numbers of the next one.
            Ok(Err(broadcast::error::RecvError::Lagged(_))) => {}
            Ok(Err(broadcast::error::RecvError::Closed)) => {
                end.stopped = Some("the daemon is shutting down".into());
                finished = true;
            }
        }
        if finished || out.len() >= FLUSH_BYTES || last_flush.elapsed() >= FLUSH_INTERVAL {
            last_flush = tokio::time::Instant::now();
            if let Some(s) = status() {
                enc.status(&s, &mut out).map_err(encode_error)?;
            }
            if finished {
                enc.trailer(&end, &mut out).map_err(encode_error)?;
            } else {
                enc.flush(&mut out).map_err(encode_error)?;
            }
            let piece = std::mem::replace(&mut out, Vec::with_capacity(FLUSH_BYTES + 4096));
            // A small write to the page cache: no need to leave the runtime thread for it.
            let written = match file.as_mut() {
                Some(f) => f
                    .file
                    .write_all(&piece)
                    .and_then(|()| if finished { f.file.sync() } else { Ok(()) })
                    .map_err(|e| (f.path.clone(), e)),
                None => Ok(()),
            };
            if let Some(tx) = &client {
                if tx.send(piece).await.is_err() {
                    client = None;
                }
            }
            if let Err((path, e)) = written {
                return Err(ApiError::new(
                    ErrorKind::Unavailable,
                    format!(
                        "record: writing {} (telemetry.record_dir): {e}; the recording stops \
                         after {} rows",
                        path.display(),
                        end.rows
                    ),
                ));
            }
            if file.is_none() && client.is_none() {
                finished = true;
            }
        }
        if finished {
            break;
        }
    }
    Ok(RecordSummary {
        rows: end.rows,
        lost_samples: end.lost_samples,
        skipped_periods: end.skipped_periods,
        file: file.map(|f| f.path),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::finger::FingerState;
    use crate::rt::channels::FingerSample;
    use crate::service::recorder::{columns, read_csv};

    fn sample(cycle: u64) -> CycleSample {
        let mut s = CycleSample {
            cycle,
            t_s: cycle as f64 * 1e-3,
            wake_latency_ns: 12_500,
            missed_periods: 0,
            fingers: [FingerSample::default(); 3],
        };
        s.fingers[1].state = FingerState::Tracking;
        s.fingers[1].position_mm = 30.5;
        s.fingers[1].reference_mm = f64::NAN;
        s.fingers[1].u_v = 5.2;
        s
    }

    fn meta() -> RecordMeta {
        RecordMeta {
            started_unix_s: 0.0,
            seconds: 0.3,
            period_us: 1000,
            sample_decimation: 1,
        }
    }

    /// A file in memory that fails with "no space" after `room` bytes.
    #[derive(Clone, Default)]
    struct Disk {
        data: Arc<std::sync::Mutex<Vec<u8>>>,
        room: Option<usize>,
    }

    impl Write for Disk {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            let mut d = self.data.lock().unwrap();
            if self.room.is_some_and(|r| d.len() + buf.len() > r) {
                return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
            }
            d.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl RecordSink for Disk {
        fn sync(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn text(d: &Disk) -> String {
        String::from_utf8(d.data.lock().unwrap().clone()).unwrap()
    }

    #[test]
    fn rows_match_the_recorder_columns() {
        let rows: Vec<_> = sample_rows(&sample(7)).collect();
        assert_eq!(rows.len(), 3, "one row per finger");
        let k = |c: &str| columns().iter().position(|x| x == c).unwrap();
        let row = &rows[1];
        assert_eq!(row.len(), columns().len());
        assert_eq!(row[k("cycle")], Some(7.0));
        assert_eq!(row[k("finger")], Some(1.0));
        assert_eq!(row[k("wake_latency_us")], Some(12.5));
        assert_eq!(row[k("state")], Some(1.0));
        assert_eq!(row[k("position_mm")], Some(30.5));
        assert_eq!(row[k("reference_mm")], None);
        assert_eq!(row[k("valve_v")], Some(5.2));
        assert_eq!(row[k("skipped_periods")], Some(0.0));
    }

    #[test]
    fn gaps_in_the_cycle_numbers_are_lost_samples() {
        let mut g = Gaps::new(1);
        assert_eq!([5, 6, 7, 10, 11].map(|c| g.lost_before(c)), [0, 0, 0, 2, 0]);
        let mut g = Gaps::new(10);
        assert_eq!([0, 10, 40, 50].map(|c| g.lost_before(c)), [0, 0, 2, 0]);
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_stream_writes_the_file_and_the_client_the_same_text_with_gaps_marked() {
        let (tx, rx) = broadcast::channel(2);
        let feeder = tokio::spawn(async move {
            let mut stalled = sample(2);
            stalled.missed_periods = 40;
            tx.send(Arc::new(vec![sample(0), sample(1), stalled]))
                .unwrap();
            // Cycles 3 and 4 never reach the recorder (an RT queue that was full).
            tx.send(Arc::new(vec![sample(5)])).unwrap();
            tokio::time::sleep(Duration::from_millis(600)).await;
            // After the deadline: not recorded.
            let _ = tx.send(Arc::new(vec![sample(99)]));
        });
        let disk = Disk::default();
        let (ctx, mut crx) = mpsc::channel::<Vec<u8>>(64);
        let file = RecordFile {
            path: PathBuf::from("/r/x.csv"),
            file: disk.clone(),
        };
        let client = tokio::spawn(async move {
            let mut got = String::new();
            while let Some(piece) = crx.recv().await {
                let piece = String::from_utf8(piece).unwrap();
                assert!(piece.ends_with('\n'), "whole lines only: {piece:?}");
                got.push_str(&piece);
            }
            got
        });
        let sum = stream(
            rx,
            Duration::from_millis(300),
            meta(),
            RecordFormat::Csv,
            Some(file),
            Some(ctx),
            || None,
        )
        .await
        .unwrap();
        let sent = client.await.unwrap();
        feeder.abort();
        assert_eq!(
            (sum.rows, sum.lost_samples, sum.skipped_periods),
            (12, 2, 40)
        );
        assert_eq!(sum.file.as_deref(), Some(Path::new("/r/x.csv")));
        let written = text(&disk);
        assert_eq!(written, sent, "the client gets the daemon's file");
        assert!(written.starts_with("# tpgd recording"), "{written}");
        assert!(written.ends_with("# end: rows = 12, lost_samples = 2, skipped_periods = 40\n"));
        let rec = read_csv(written.as_bytes(), Path::new("x.csv")).unwrap();
        let k = |c: &str| rec.columns.iter().position(|x| x == c).unwrap();
        let at = |cycle: f64, c: &str| {
            rec.rows
                .iter()
                .filter(|r| r[k("cycle")] == Some(cycle))
                .map(|r| r[k(c)])
                .collect::<Vec<_>>()
        };
        assert_eq!(at(2.0, "skipped_periods"), [Some(40.0); 3]);
        assert_eq!(at(1.0, "skipped_periods"), [Some(0.0); 3]);
        assert_eq!(at(5.0, "lost_samples"), [Some(2.0); 3]);
        assert!(at(99.0, "cycle").is_empty());
    }

    #[tokio::test(flavor = "current_thread")]
    async fn an_mcap_stream_sends_the_file_in_whole_chunks_with_the_status_channels() {
        let (tx, rx) = broadcast::channel(64);
        let feeder = tokio::spawn(async move {
            for c in 0..30u64 {
                let _ = tx.send(Arc::new((c * 10..c * 10 + 10).map(sample).collect()));
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        });
        let disk = Disk::default();
        let (ctx, mut crx) = mpsc::channel::<Vec<u8>>(64);
        let client = tokio::spawn(async move {
            let mut pieces = Vec::new();
            while let Some(p) = crx.recv().await {
                pieces.push(p);
            }
            pieces
        });
        let mut polls = 0u64;
        let sum = stream(
            rx,
            Duration::from_millis(250),
            meta(),
            RecordFormat::Mcap,
            Some(RecordFile {
                path: PathBuf::from("/r/z.mcap"),
                file: disk.clone(),
            }),
            Some(ctx),
            || {
                polls += 1;
                Some(EngineStatus {
                    cycles: polls,
                    ..EngineStatus::default()
                })
            },
        )
        .await
        .unwrap();
        feeder.abort();
        let pieces = client.await.unwrap();
        let written = disk.data.lock().unwrap().clone();
        assert_eq!(
            pieces.concat(),
            written,
            "the client gets the daemon's file"
        );
        assert!(pieces.len() >= 2, "{} pieces", pieces.len());
        // Every prefix of whole pieces is a readable file.
        let mut upto = 0;
        for p in &pieces[..pieces.len() - 1] {
            upto += p.len();
            assert!(crate::service::recorder::read_mcap(&written[..upto], Path::new("z")).is_ok());
        }
        let rec = crate::service::recorder::read_bytes(&written, Path::new("z.mcap")).unwrap();
        assert_eq!(rec.rows.len() as u64, sum.rows);
        assert!(sum.rows >= 3 * 100, "{sum:?}");
        let summary = mcap::Summary::read(&written).unwrap().unwrap();
        let stats = summary.stats.unwrap();
        let id = |t: &str| summary.channels.values().find(|c| c.topic == t).unwrap().id;
        assert_eq!(stats.channel_message_counts[&id("/tpgd/status")], polls);
        assert_eq!(stats.channel_message_counts[&id("/tpgd/rt")], polls);
        assert_eq!(
            stats.channel_message_counts[&id("/tpgd/finger/2")],
            sum.rows / 3
        );
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_full_disk_ends_the_recording_with_an_error_and_keeps_what_was_written() {
        let (tx, rx) = broadcast::channel(64);
        let disk = Disk {
            room: Some(100_000),
            ..Disk::default()
        };
        let feeder = tokio::spawn(async move {
            for c in 0..100u64 {
                let _ = tx.send(Arc::new((c * 10..c * 10 + 10).map(sample).collect()));
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        });
        let e = stream(
            rx,
            Duration::from_secs(5),
            meta(),
            RecordFormat::Csv,
            Some(RecordFile {
                path: PathBuf::from("/r/full.csv"),
                file: disk.clone(),
            }),
            None,
            || None,
        )
        .await
        .unwrap_err();
        feeder.abort();
        assert_eq!(e.kind, ErrorKind::Unavailable);
        assert!(
            e.message.contains("/r/full.csv") && e.message.contains("telemetry.record_dir"),
            "{e}"
        );
        assert!(e.message.contains("No space left"), "{e}");
        let kept = read_csv(text(&disk).as_bytes(), Path::new("full.csv")).unwrap();
        assert!(
            !kept.rows.is_empty(),
            "the rows written before stay readable"
        );
    }

    #[tokio::test(flavor = "current_thread")]
    async fn the_file_goes_on_when_the_client_leaves_and_without_a_file_it_stops() {
        let (tx, rx) = broadcast::channel(64);
        let rx2 = tx.subscribe();
        let feeder = tokio::spawn(async move {
            for c in 0..40u64 {
                let _ = tx.send(Arc::new(vec![sample(c)]));
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        });
        let disk = Disk::default();
        let (ctx, crx) = mpsc::channel(4);
        drop(crx);
        let sum = stream(
            rx,
            Duration::from_millis(300),
            meta(),
            RecordFormat::Csv,
            Some(RecordFile {
                path: PathBuf::from("/r/y.csv"),
                file: disk.clone(),
            }),
            Some(ctx),
            || None,
        )
        .await
        .unwrap();
        assert!(sum.rows > 3 * 10, "{sum:?}");
        assert!(text(&disk).contains("# end:"));
        let (ctx, crx) = mpsc::channel(4);
        drop(crx);
        let t0 = tokio::time::Instant::now();
        let sum = stream::<Disk>(
            rx2,
            Duration::from_secs(5),
            meta(),
            RecordFormat::Csv,
            None,
            Some(ctx),
            || None,
        )
        .await
        .unwrap();
        assert!(
            t0.elapsed() < Duration::from_secs(1),
            "stopped when nobody reads"
        );
        assert_eq!(sum.file, None);
        feeder.abort();
    }

    #[test]
    fn record_dir_problems_name_the_key() {
        let dir = tempfile::tempdir().unwrap();
        // Missing, its parent present: created.
        let d = dir.path().join("records");
        let f = create_file(&d, RecordFormat::Csv, 1_797_442_800).unwrap();
        assert!(f.path.starts_with(&d));
        let name = f.path.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            name.starts_with("record-20261216T") && name.ends_with(".csv"),
            "{name}"
        );
        // Two at the same second: two files.
        let g = create_file(&d, RecordFormat::Csv, 1_797_442_800).unwrap();
        assert_ne!(f.path, g.path);
        // Missing parent.
        let e = create_file(&dir.path().join("no/such"), RecordFormat::Csv, 0).unwrap_err();
        assert!(
            e.message.contains("telemetry.record_dir") && e.message.contains("no/such"),
            "{e}"
        );
        // A file where the directory should be.
        let plain = dir.path().join("plain");
        std::fs::write(&plain, "x").unwrap();
        let e = create_file(&plain, RecordFormat::Csv, 0).unwrap_err();
        assert!(e.message.contains("telemetry.record_dir"), "{e}");
    }

    #[test]
    fn utc_stamps_are_civil_dates() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        assert_eq!(utc_stamp(951_782_400), "20000229T000000Z");
        assert_eq!(utc_stamp(1_797_442_815), "20261216T174015Z");
    }

    #[test]
    fn recordings_beyond_the_cap_are_busy() {
        let slots = RecordSlots::new(2);
        let a = slots.take().unwrap();
        let _b = slots.take().unwrap();
        let e = slots.take().unwrap_err();
        assert_eq!(e.kind, ErrorKind::Busy);
        assert!(e.message.contains("2 recordings are running"), "{e}");
        drop(a);
        assert!(slots.take().is_ok());
    }
}
