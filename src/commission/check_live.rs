//! The checks through a running daemon (`tpgctl check`): a [`CheckRig`] over the operator API,
//! and [`check_fingers`], the library call the commissioning wizard uses.
//!
//! Each drive is one `excite` request (the setpoint, then the park at the closed centre) played
//! while a `record` request streams the finger's rows; `status` is polled every few
//! milliseconds to end the drive (a second `excite`, the park alone, supersedes it) once the
//! finger has travelled far enough.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::commission::checks::{
    drive_program, finish_program, run_finger_check, CheckParams, CheckRig, CheckRunError,
    FingerCheck, FingerFacts, Played,
};
use crate::config::Config;
use crate::control::excite::ValveProgram;
use crate::control::record::SampleRecord;
use crate::service::api::{self, ClientError, Reply, Request};

/// How often a drive polls the finger's position, ms.
const POLL_MS: u64 = 5;

/// Extra recording after a drive's longest duration, s (the request's start and the stream's
/// last piece).
const RECORD_EXTRA_S: f64 = 0.4;

/// Why a daemon experiment failed.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The socket.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The daemon answered with an error.
    #[error("tpgd refused {what}: {message}")]
    Refused {
        /// The request.
        what: &'static str,
        /// Its error message.
        message: String,
    },
    /// A reply of the wrong kind, or a finger missing from `status`.
    #[error("tpgd answered {what} unexpectedly: {detail}")]
    Unexpected {
        /// The request.
        what: &'static str,
        /// What came.
        detail: String,
    },
    /// The recording could not be read.
    #[error("reading the recording: {0}")]
    Record(String),
    /// The async runtime.
    #[error("starting the async runtime: {0}")]
    Runtime(std::io::Error),
}

/// One finger of a running daemon as a [`CheckRig`].
pub struct LiveRig {
    rt: tokio::runtime::Runtime,
    socket: PathBuf,
    finger: usize,
    t0: Instant,
}

impl LiveRig {
    /// A rig for `finger` of the daemon at `socket`.
    pub fn new(socket: &Path, finger: usize) -> Result<Self, LiveError> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(LiveError::Runtime)?;
        Ok(Self {
            rt,
            socket: socket.to_path_buf(),
            finger,
            t0: Instant::now(),
        })
    }
}

async fn call(socket: &Path, req: &Request) -> Result<Reply, LiveError> {
    match api::call(socket, req).await? {
        Reply::Error(e) => Err(LiveError::Refused {
            what: req.name(),
            message: e.message,
        }),
        r => Ok(r),
    }
}

/// The finger's (position, program id, program end) from `status`.
async fn finger_status(
    socket: &Path,
    finger: usize,
) -> Result<(f64, Option<(u64, Option<String>)>), LiveError> {
    let Reply::Status(s) = call(socket, &Request::Status {}).await? else {
        return Err(LiveError::Unexpected {
            what: "status",
            detail: "not a status reply".into(),
        });
    };
    let f = s.fingers.get(finger).ok_or(LiveError::Unexpected {
        what: "status",
        detail: format!("no finger {finger}"),
    })?;
    Ok((
        f.position_mm.unwrap_or(f64::NAN),
        f.program.as_ref().map(|p| (p.id, p.end.clone())),
    ))
}

async fn excite(socket: &Path, finger: usize, program: ValveProgram) -> Result<u64, LiveError> {
    match call(socket, &Request::Excite { finger, program }).await? {
        Reply::Ack(a) => Ok(a.id),
        other => Err(LiveError::Unexpected {
            what: "excite",
            detail: format!("{other:?}"),
        }),
    }
}

impl LiveRig {
    async fn drive_async(
        &self,
        v: f64,
        max_s: f64,
        travel_mm: f64,
        window: (f64, f64),
        park_v: f64,
    ) -> Result<Played, LiveError> {
        let socket = self.socket.clone();
        let i = self.finger;
        let record = tokio::spawn({
            let socket = socket.clone();
            async move {
                let mut text = String::new();
                let reply = api::call_streaming(
                    &socket,
                    &Request::Record {
                        seconds: max_s + RECORD_EXTRA_S,
                        format: crate::service::recorder::RecordFormat::Csv,
                    },
                    |piece| {
                        text.push_str(&String::from_utf8_lossy(piece));
                        Ok(())
                    },
                )
                .await;
                (reply, text)
            }
        });
        // Let the recording start before the drive.
        tokio::time::sleep(Duration::from_millis(20)).await;
        let (x0, _) = finger_status(&socket, i).await?;
        let id = excite(&socket, i, drive_program(v, max_s, window, park_v)).await?;
        let start = Instant::now();
        let mut end = None;
        loop {
            tokio::time::sleep(Duration::from_millis(POLL_MS)).await;
            let (x, program) = finger_status(&socket, i).await?;
            if let Some((pid, Some(e))) = program {
                if pid == id {
                    end = Some(e);
                    break;
                }
            }
            if (x - x0).abs() >= travel_mm {
                // Park (superseding the drive).
                excite(
                    &socket,
                    i,
                    drive_program(park_v, 0.001, (-1e6, 1e6), park_v),
                )
                .await?;
                break;
            }
            if start.elapsed().as_secs_f64() >= max_s {
                // The drive segment is over; the program parks by itself.
                break;
            }
        }
        let (reply, text) = record.await.map_err(|e| LiveError::Record(e.to_string()))?;
        match reply? {
            Reply::Record(_) => {}
            Reply::Error(e) => {
                return Err(LiveError::Refused {
                    what: "record",
                    message: e.message,
                })
            }
            other => {
                return Err(LiveError::Unexpected {
                    what: "record",
                    detail: format!("{other:?}"),
                })
            }
        }
        let rows = crate::sim::record::read_csv(text.as_bytes())
            .map_err(|e| LiveError::Record(e.to_string()))?;
        // The drive's own rows: this finger, open loop (state 3), at the drive's setpoint, up to
        // the first row of anything else after it began.
        let mut out: Vec<SampleRecord> = Vec::new();
        for r in rows.into_iter().filter(|r| r.finger_index() == Some(i)) {
            let ours = r.state == 3.0 && (r.valve_v - v).abs() < 1e-6;
            if ours {
                out.push(r);
            } else if !out.is_empty() {
                break;
            }
        }
        let end = end.map(|e| match e.as_str() {
            "completed" => crate::control::excite::ProgramEnd::Completed,
            "window" => crate::control::excite::ProgramEnd::Window,
            "speed" => crate::control::excite::ProgramEnd::Speed,
            _ => crate::control::excite::ProgramEnd::Superseded,
        });
        Ok(Played { rows: out, end })
    }
}

impl CheckRig for LiveRig {
    type Error = LiveError;

    fn position_mm(&mut self, settle_s: f64) -> Result<f64, LiveError> {
        let (socket, i) = (self.socket.clone(), self.finger);
        self.rt.block_on(async move {
            tokio::time::sleep(Duration::from_secs_f64(settle_s)).await;
            Ok(finger_status(&socket, i).await?.0)
        })
    }

    fn drive(
        &mut self,
        valve_v: f64,
        max_s: f64,
        travel_mm: f64,
        window_mm: (f64, f64),
        park_v: f64,
    ) -> Result<Played, LiveError> {
        self.rt
            .block_on(self.drive_async(valve_v, max_s, travel_mm, window_mm, park_v))
    }

    fn finish(&mut self) -> Result<(), LiveError> {
        let (socket, i) = (self.socket.clone(), self.finger);
        self.rt.block_on(async move {
            excite(&socket, i, finish_program()).await?;
            Ok(())
        })
    }

    fn now_s(&mut self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
}

/// Why [`check_fingers`] could not produce a result.
pub type CheckError = CheckRunError<LiveError>;

/// Runs the checks on `fingers` of the daemon at `socket`, configured as `config` (the file the
/// daemon runs: the fingers' soft limits, `valve_sign` and calibration), in order, stopping at
/// the first finger with a problem (its result is the last one returned). The wizard's entry
/// point; `tpgctl check` prints what it returns.
pub fn check_fingers(
    socket: &Path,
    config: &Config,
    fingers: &[usize],
    params: &CheckParams,
) -> Result<Vec<FingerCheck>, CheckError> {
    let mut out = Vec::new();
    for &i in fingers {
        let facts = FingerFacts::from_config(i, &config.finger[i]);
        let mut p = params.clone();
        p.rod_side_area_ratio = config.finger[i].stop.rod_side_area_ratio;
        let mut rig = LiveRig::new(socket, i).map_err(|cause| CheckRunError::Rig {
            finger: i,
            what: "connecting".into(),
            cause,
        })?;
        let r = run_finger_check(&mut rig, &facts, &p)?;
        let failed = !r.passed();
        out.push(r);
        if failed {
            break;
        }
    }
    Ok(out)
}
