//! Applying a config fragment to the running daemon's config file (`tpgctl commission`, the
//! last step; docs/commissioning.md "Applying").
//!
//! A fragment is a TOML document holding only `[[finger]]` tables, finger 0 first, each with the
//! keys to change in the daemon's schema (`src/config.rs`): the `controller` subtree from the
//! tuner, `stop.null_v` and `calibration.pressure_*` from the checks. An empty `[[finger]]`
//! table leaves that finger alone, so a fragment for finger 2 alone has three tables.
//!
//! 1. [`Proposal::new`] merges the fragment into the file's text with `toml_edit`, so every
//!    comment and the layout of the operator's file stay; a key the file already has keeps its
//!    place and its comment, a key it lacks is added to its table. A table that switches an
//!    enum's variant (`method = { gl = .. }` → `{ oustaloup = .. }`, a `kind` that changes) is
//!    replaced whole rather than merged, which would leave both variants' keys. The merged text
//!    must pass the daemon's own parse and checks ([`Config::load_str`]), and
//!    [`crate::config::diff`] says what of it a reload applies live and what needs a restart.
//! 2. [`Proposal::diff`] is the unified diff shown to the operator.
//! 3. [`Proposal::apply`] writes the file atomically (a temporary file beside it, synced, renamed
//!    over it; a symbolic link or anything but a regular file is refused, as
//!    [`crate::service::outfile`] does; the old file's mode and, where allowed, owner are kept),
//!    after checking that nobody changed the file since the proposal was made. Then it asks the
//!    daemon to `reload` and checks the acknowledgement: the daemon's running controller of
//!    every finger the fragment retunes must equal the new file's (whichever reload applied it:
//!    ours, or the file watcher's when `[reload] watch_file = true`). A reload the daemon
//!    refuses puts the previous file back (same atomic write) and says why.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use toml_edit::{DocumentMut, Item, Table, TableLike, Value};

use crate::config::{CheckedConfig, Config, ConfigDiff};
use crate::protocol::FINGERS;
use crate::service::api::ReloadReport;

/// Why a fragment could not be proposed or applied.
#[derive(Debug, thiserror::Error)]
pub enum ApplyError {
    /// The fragment is not TOML.
    #[error("{origin}: not a TOML document: {message}")]
    FragmentSyntax {
        /// Where the fragment came from.
        origin: String,
        /// toml_edit's message (it quotes the line).
        message: String,
    },
    /// The fragment has something other than up to three `[[finger]]` tables.
    #[error("{origin}: {message}")]
    FragmentShape {
        /// Where the fragment came from.
        origin: String,
        /// What is wrong, naming the key.
        message: String,
    },
    /// The config file could not be read or is not TOML.
    #[error("{0}")]
    Config(#[from] crate::config::ConfigError),
    /// The config file is not something `toml_edit` can edit (it parsed for the daemon, so this
    /// means a document toml and toml_edit disagree on).
    #[error("{path}: cannot edit the file as TOML: {message}")]
    ConfigSyntax {
        /// The file.
        path: PathBuf,
        /// toml_edit's message.
        message: String,
    },
    /// The file's `finger` key is not an array of three tables.
    #[error(
        "{path}: `finger` is not an array of [[finger]] tables (the daemon needs exactly three)"
    )]
    NoFingerTables {
        /// The file.
        path: PathBuf,
    },
    /// The merged file fails the daemon's checks; nothing was written.
    #[error(
        "the config with the fragment merged in would be refused by tpgd, nothing written: {0}"
    )]
    Merged(crate::config::ConfigError),
    /// The file is a symbolic link: the wizard edits only the real file.
    #[error("{path}: is a symbolic link; not followed and not replaced (give the real path with --config)")]
    Symlink {
        /// The file.
        path: PathBuf,
    },
    /// The file is not a regular file.
    #[error("{path}: is not a regular file; not replaced")]
    NotRegular {
        /// The file.
        path: PathBuf,
    },
    /// The file changed since the proposal was read from it.
    #[error("{path}: changed since the proposal was made (someone edited it); nothing written, run the step again")]
    Changed {
        /// The file.
        path: PathBuf,
    },
    /// An OS error at one step of writing.
    #[error("{path}: {what}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The step.
        what: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The daemon could not be asked (not reachable, or the request failed).
    #[error("asking tpgd to reload: {why}; {restored}")]
    ReloadFailed {
        /// What went wrong.
        why: String,
        /// What became of the file.
        restored: String,
    },
    /// The daemon refused the reload; the previous file was put back (or why not).
    #[error("tpgd refused the reload: {why}; {restored}")]
    ReloadRefused {
        /// The daemon's reason (the key path, the value, what is allowed).
        why: String,
        /// What became of the file.
        restored: String,
    },
    /// The reload was applied, but not to every finger the fragment retunes.
    #[error("the reload did not retune every finger: {why}; the file keeps the new values (`tpgctl reload` retries)")]
    NotAcknowledged {
        /// Which finger runs what.
        why: String,
    },
}

/// A parsed fragment: one table per finger, finger 0 first (fewer than three: the rest are
/// left alone).
#[derive(Debug, Clone)]
pub struct Fragment {
    fingers: Vec<Table>,
}

impl Fragment {
    /// Parses a fragment (module doc); `origin` names it in messages.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ApplyError> {
        let doc: DocumentMut =
            text.parse()
                .map_err(|e: toml_edit::TomlError| ApplyError::FragmentSyntax {
                    origin: origin.to_string(),
                    message: e.to_string().trim_end().to_string(),
                })?;
        let shape = |message: String| ApplyError::FragmentShape {
            origin: origin.to_string(),
            message,
        };
        if let Some((k, _)) = doc.iter().find(|(k, _)| *k != "finger") {
            return Err(shape(format!(
                "`{k}`: a config fragment holds only [[finger]] tables"
            )));
        }
        let fingers: Vec<Table> = match doc.get("finger") {
            None => Vec::new(),
            Some(Item::ArrayOfTables(a)) => a.iter().cloned().collect(),
            Some(_) => {
                return Err(shape(
                    "`finger`: must be [[finger]] tables, one per finger in order".into(),
                ))
            }
        };
        if fingers.len() > FINGERS {
            return Err(shape(format!(
                "{} [[finger]] tables: the gripper has {FINGERS} fingers",
                fingers.len()
            )));
        }
        Ok(Self { fingers })
    }

    /// A fragment from tables built in code (finger 0 first).
    pub fn from_tables(fingers: Vec<Table>) -> Result<Self, ApplyError> {
        if fingers.len() > FINGERS {
            return Err(ApplyError::FragmentShape {
                origin: "fragment".into(),
                message: format!("{} finger tables: the gripper has {FINGERS}", fingers.len()),
            });
        }
        Ok(Self { fingers })
    }

    /// The fingers the fragment has keys for.
    pub fn fingers(&self) -> Vec<usize> {
        (0..self.fingers.len())
            .filter(|&i| !self.fingers[i].is_empty())
            .collect()
    }

    /// The fragment as TOML text.
    pub fn to_toml(&self) -> String {
        let mut doc = DocumentMut::new();
        let mut aot = toml_edit::ArrayOfTables::new();
        for t in &self.fingers {
            aot.push(t.clone());
        }
        doc.insert("finger", Item::ArrayOfTables(aot));
        doc.to_string()
    }

    /// Merges `other` over this fragment (its keys win): the checks' fragment and the tuner's
    /// become one.
    pub fn merged_with(mut self, other: &Fragment) -> Self {
        while self.fingers.len() < other.fingers.len() {
            self.fingers.push(Table::new());
        }
        for (dst, src) in self.fingers.iter_mut().zip(&other.fingers) {
            merge_table(dst, src);
        }
        self
    }
}

/// `a` and `b` are two variants of one enum: externally tagged (single-key tables with
/// different keys: `gl` vs `oustaloup`) or internally tagged (a `kind` that differs).
fn variant_switch(a: &dyn TableLike, b: &dyn TableLike) -> bool {
    let single = |t: &dyn TableLike| {
        let mut keys = t.iter().map(|(k, _)| k.to_string());
        match (keys.next(), keys.next()) {
            (Some(k), None) => Some(k),
            _ => None,
        }
    };
    if let (Some(x), Some(y)) = (single(a), single(b)) {
        if x != y {
            return true;
        }
    }
    match (a.get("kind"), b.get("kind")) {
        (Some(x), Some(y)) => x.as_str() != y.as_str(),
        _ => false,
    }
}

/// A fragment value without the fragment's own formatting.
fn clean_value(v: &Value) -> Value {
    let mut v = v.clone();
    v.decor_mut().clear();
    if let Value::InlineTable(t) = &mut v {
        t.fmt();
    }
    v
}

/// `src`'s table content as inline-table items (`src` is a standard or inline table).
fn entries(src: &dyn TableLike) -> Vec<(String, Item)> {
    src.iter()
        .map(|(k, item)| (k.to_string(), item.clone()))
        .collect()
}

/// Replaces `dst`'s content with `src`'s, keeping `dst`'s own place, header and comments.
fn replace_item(dst: &mut Item, src: &Item) {
    match dst {
        Item::Table(d) => {
            if let Some(st) = src.as_table_like() {
                d.clear();
                for (k, item) in entries(st) {
                    d.insert(&k, clean_item(&item));
                }
                return;
            }
        }
        Item::Value(d) => {
            let new = match src {
                Item::Value(v) => Some(clean_value(v)),
                Item::Table(t) => Some(Value::InlineTable(t.clone().into_inline_table())),
                other => other.clone().into_value().ok(),
            };
            if let Some(new) = new {
                let decor = d.decor().clone();
                *d = new;
                *d.decor_mut() = decor;
                return;
            }
        }
        _ => {}
    }
    *dst = clean_item(src);
}

/// A fragment item without the fragment's formatting (tables keep their structure).
fn clean_item(item: &Item) -> Item {
    match item {
        Item::Value(v) => Item::Value(clean_value(v)),
        Item::Table(t) => {
            let mut n = Table::new();
            n.set_implicit(t.is_implicit());
            for (k, i) in t.iter() {
                n.insert(k, clean_item(i));
            }
            Item::Table(n)
        }
        other => other.clone(),
    }
}

/// Merges `src` into `dst` (module doc): tables recursively, values replaced in place.
fn merge_table(dst: &mut dyn TableLike, src: &dyn TableLike) {
    for (key, s) in src.iter() {
        match dst.get_mut(key) {
            Some(d) => {
                let recurse = match (d.as_table_like(), s.as_table_like()) {
                    (Some(dt), Some(st)) => !variant_switch(dt, st),
                    _ => false,
                };
                if recurse {
                    if let (Some(dt), Some(st)) = (d.as_table_like_mut(), s.as_table_like()) {
                        merge_table(dt, st);
                    }
                } else {
                    replace_item(d, s);
                }
            }
            None => {
                dst.insert(key, clean_item(s));
            }
        }
    }
}

/// The file's text with the fragment merged in (module doc, step 1), not yet checked.
pub fn merge_text(path: &Path, text: &str, fragment: &Fragment) -> Result<String, ApplyError> {
    let mut doc: DocumentMut =
        text.parse()
            .map_err(|e: toml_edit::TomlError| ApplyError::ConfigSyntax {
                path: path.to_path_buf(),
                message: e.to_string().trim_end().to_string(),
            })?;
    let Some(Item::ArrayOfTables(aot)) = doc.get_mut("finger") else {
        return Err(ApplyError::NoFingerTables {
            path: path.to_path_buf(),
        });
    };
    if aot.len() < fragment.fingers.len() {
        return Err(ApplyError::NoFingerTables {
            path: path.to_path_buf(),
        });
    }
    for (i, src) in fragment.fingers.iter().enumerate() {
        if let Some(dst) = aot.get_mut(i) {
            merge_table(dst, src);
        }
    }
    Ok(doc.to_string())
}

/// A change to the config file, checked, not yet written.
#[derive(Debug)]
pub struct Proposal {
    /// The config file.
    pub path: PathBuf,
    /// Its text when the proposal was made.
    pub old_text: String,
    /// The text to write.
    pub new_text: String,
    /// The new file, checked as the daemon checks it.
    pub config: CheckedConfig,
    /// What a reload does with it (against the old file).
    pub diff: ConfigDiff,
}

impl Proposal {
    /// Reads `path` (a regular file, as the daemon reads it), merges `fragment` and checks the
    /// result (module doc, step 1).
    pub fn new(path: &Path, fragment: &Fragment) -> Result<Self, ApplyError> {
        let old_text = crate::config::read_text(path)?;
        Self::from_text(path, old_text, fragment)
    }

    /// As [`Proposal::new`] on text already read from `path`.
    pub fn from_text(
        path: &Path,
        old_text: String,
        fragment: &Fragment,
    ) -> Result<Self, ApplyError> {
        let origin = path.display().to_string();
        let old = Config::load_str(&old_text, &origin)?;
        let new_text = merge_text(path, &old_text, fragment)?;
        let config = Config::load_str(&new_text, &origin).map_err(ApplyError::Merged)?;
        let diff = crate::config::diff(&old, &config);
        Ok(Self {
            path: path.to_path_buf(),
            old_text,
            new_text,
            config,
            diff,
        })
    }

    /// The file would not change.
    pub fn is_noop(&self) -> bool {
        self.old_text == self.new_text
    }

    /// The unified diff of the change (3 lines of context), headed by the file's name.
    pub fn diff_text(&self) -> String {
        let name = self.path.display().to_string();
        similar::TextDiff::from_lines(&self.old_text, &self.new_text)
            .unified_diff()
            .context_radius(3)
            .header(&name, &format!("{name} (proposed)"))
            .to_string()
    }

    /// The fingers whose controller a reload swaps, with "bumpless" or "restart".
    pub fn retunes(&self) -> Vec<(usize, &'static str)> {
        self.diff
            .retunes()
            .map(|(id, kind)| {
                (
                    id.index(),
                    match kind {
                        crate::config::ChangeKind::Bumpless => "bumpless",
                        _ => "restart",
                    },
                )
            })
            .collect()
    }

    /// Writes the new file and has the daemon reload it (module doc, step 3).
    pub fn apply(&self, daemon: &mut dyn Reloader) -> Result<Applied, ApplyError> {
        write_config(&self.path, &self.new_text, &self.old_text)?;
        let restore = |why: &str| -> String {
            match write_config(&self.path, &self.old_text, &self.new_text) {
                Ok(()) => format!("the previous {} is back in place", self.path.display()),
                Err(e) => format!(
                    "putting the previous file back FAILED ({e}); {} holds the proposed text \
                     ({why})",
                    self.path.display()
                ),
            }
        };
        let report = match daemon.reload() {
            Ok(r) => r,
            Err(why) => {
                let restored = restore(&why);
                return Err(ApplyError::ReloadFailed { why, restored });
            }
        };
        if !report.applied {
            let why = report
                .error
                .clone()
                .unwrap_or_else(|| "no reason given".into());
            let restored = restore(&why);
            return Err(ApplyError::ReloadRefused { why, restored });
        }
        // The acknowledgement: every finger the fragment retunes runs the new file's
        // controller (the file watcher's reload may have been the one that applied it).
        let running = daemon
            .running_controllers()
            .map_err(|why| ApplyError::NotAcknowledged {
                why: format!("reading the running controllers back: {why}"),
            })?;
        let mut missing = Vec::new();
        for (i, _) in self.retunes() {
            let want = serde_json::to_value(&self.config.finger[i].controller).ok();
            if running.get(i).cloned().flatten() != want {
                missing.push(format!("finger {i} still runs its previous controller"));
            }
        }
        if !missing.is_empty() {
            let mut why = missing.join("; ");
            if let Some(e) = &report.error {
                why.push_str(&format!(" (tpgd: {e})"));
            }
            return Err(ApplyError::NotAcknowledged { why });
        }
        Ok(Applied { report })
    }
}

/// What the daemon said to an applied proposal.
#[derive(Debug, Clone)]
pub struct Applied {
    /// The reload's report (per-finger retunes, keys needing a restart).
    pub report: ReloadReport,
}

/// The daemon side of [`Proposal::apply`]: the API socket in tpgctl, a fake in tests.
pub trait Reloader {
    /// Sends `reload` and returns the daemon's report; `Err` when it could not be asked.
    fn reload(&mut self) -> Result<ReloadReport, String>;
    /// Each finger's running controller as `status` reports it (`None`: not reported).
    fn running_controllers(&mut self) -> Result<Vec<Option<serde_json::Value>>, String>;
}

/// Writes `text` over `path` atomically (module doc) if the file still holds `expected`.
pub fn write_config(path: &Path, text: &str, expected: &str) -> Result<(), ApplyError> {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
    let io = |what: &'static str| {
        let path = path.to_path_buf();
        move |source| ApplyError::Io { path, what, source }
    };
    let check = || -> Result<std::fs::Metadata, ApplyError> {
        let meta = std::fs::symlink_metadata(path).map_err(io("inspecting the file"))?;
        if meta.file_type().is_symlink() {
            return Err(ApplyError::Symlink {
                path: path.to_path_buf(),
            });
        }
        if !meta.file_type().is_file() {
            return Err(ApplyError::NotRegular {
                path: path.to_path_buf(),
            });
        }
        Ok(meta)
    };
    let meta = check()?;
    if crate::config::read_text(path)? != expected {
        return Err(ApplyError::Changed {
            path: path.to_path_buf(),
        });
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}."))
        .suffix(".tmp")
        .make_in(dir, |p| {
            std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .mode(0o600)
                .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
                .open(p)
        })
        .map_err(io("creating a temporary file in its directory"))?;
    tmp.write_all(text.as_bytes()).map_err(io("writing"))?;
    let file = tmp.as_file();
    // The old file's owner (allowed for root, or a no-op for the owner) and mode.
    let _ = std::os::unix::fs::fchown(file, Some(meta.uid()), Some(meta.gid()));
    file.set_permissions(std::fs::Permissions::from_mode(meta.mode() & 0o7777))
        .map_err(io("setting the mode"))?;
    file.sync_all().map_err(io("writing"))?;
    // Again, just before the rename: a link may have been planted meanwhile.
    check()?;
    tmp.persist(path).map(drop).map_err(|e| ApplyError::Io {
        path: path.to_path_buf(),
        what: "renaming the new file into place",
        source: e.error,
    })?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DEFAULT_CONFIG_TOML;

    const FRAGMENT: &str = r#"
[[finger]]

[[finger]]
[finger.controller.fopid]
kp = 0.5
ki = 3.25
[finger.controller.ac_ppf]
rho_inf_mm = 3.0
[finger.stop]
null_v = 4.8

[[finger]]
"#;

    fn file(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("tpgd.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    /// A daemon that answers `reload` with a given report and reports given controllers.
    struct Fake {
        report: Result<ReloadReport, String>,
        running: Vec<Option<serde_json::Value>>,
        reloads: usize,
        seen_text: Option<String>,
        path: PathBuf,
    }

    impl Reloader for Fake {
        fn reload(&mut self) -> Result<ReloadReport, String> {
            self.reloads += 1;
            self.seen_text = std::fs::read_to_string(&self.path).ok();
            self.report.clone()
        }
        fn running_controllers(&mut self) -> Result<Vec<Option<serde_json::Value>>, String> {
            Ok(self.running.clone())
        }
    }

    fn report(applied: bool, error: Option<&str>) -> ReloadReport {
        ReloadReport {
            trigger: "api".into(),
            applied,
            error: error.map(str::to_string),
            retunes: Vec::new(),
            needs_restart: Vec::new(),
            service_keys: Vec::new(),
            unix_time_s: 0.0,
        }
    }

    #[test]
    fn the_merge_changes_only_the_fragments_keys_and_keeps_every_comment() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(dir.path(), DEFAULT_CONFIG_TOML);
        let f = Fragment::parse(FRAGMENT, "frag.toml").unwrap();
        assert_eq!(f.fingers(), vec![1]);
        let p = Proposal::new(&path, &f).unwrap();
        // Every comment line of the original is still there, in order.
        let comments = |t: &str| -> Vec<String> {
            t.lines()
                .filter(|l| l.trim_start().starts_with('#'))
                .map(str::to_string)
                .collect()
        };
        assert_eq!(comments(&p.old_text), comments(&p.new_text));
        let c = &p.config;
        let d = Config::load_str(DEFAULT_CONFIG_TOML, "d").unwrap();
        assert_eq!(c.finger[1].controller.fopid.kp, 0.5);
        assert_eq!(c.finger[1].controller.fopid.ki, 3.25);
        assert_eq!(c.finger[1].controller.ac_ppf.rho_inf_mm, 3.0);
        assert_eq!(c.finger[1].stop.null_v, Some(4.8));
        // Fingers 0 and 2 and every other key of finger 1 as before.
        assert_eq!(c.finger[0], d.finger[0]);
        assert_eq!(c.finger[2], d.finger[2]);
        assert_eq!(
            c.finger[1].controller.fopid.kd,
            d.finger[1].controller.fopid.kd
        );
        assert_eq!(c.rt, d.rt);
        // The live retune of finger 1, bumpless (gains and envelope only); null_v needs a
        // restart.
        assert_eq!(p.retunes(), vec![(1, "bumpless")]);
        assert_eq!(
            p.diff.needs_restart,
            vec!["finger[1].stop.null_v".to_string()]
        );
    }

    #[test]
    fn the_diff_shows_the_changed_lines_with_their_context_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(dir.path(), DEFAULT_CONFIG_TOML);
        let f = Fragment::parse(FRAGMENT, "frag.toml").unwrap();
        let p = Proposal::new(&path, &f).unwrap();
        let d = p.diff_text();
        let name = path.display().to_string();
        assert!(
            d.starts_with(&format!("--- {name}\n+++ {name} (proposed)\n")),
            "{d}"
        );
        let minus: Vec<&str> = d
            .lines()
            .filter(|l| l.starts_with('-') && !l.starts_with("---"))
            .collect();
        let plus: Vec<&str> = d
            .lines()
            .filter(|l| l.starts_with('+') && !l.starts_with("+++"))
            .collect();
        assert_eq!(
            minus,
            vec![
                "-kp = 0.001",
                "-ki = 7.577496769438039",
                "-rho_inf_mm = 4.0"
            ],
            "{d}"
        );
        assert_eq!(
            plus,
            vec![
                "+null_v = 4.8",
                "+kp = 0.5",
                "+ki = 3.25",
                "+rho_inf_mm = 3.0"
            ],
            "{d}"
        );
        // Context: the comment above kp is shown.
        assert!(d.contains(" # Kp, V per unit of the FOPID input"), "{d}");
        // The same fragment again changes nothing.
        std::fs::write(&path, &p.new_text).unwrap();
        let again = Proposal::new(&path, &f).unwrap();
        assert!(again.is_noop());
        assert_eq!(again.diff_text(), "");
    }

    #[test]
    fn a_variant_switch_replaces_the_table_and_new_tables_are_added() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(dir.path(), DEFAULT_CONFIG_TOML);
        let f = Fragment::parse(
            "[[finger]]\n[finger.controller.fopid.method]\n\
             oustaloup = { order_n = 5, omega_b_rad_s = 0.01, omega_h_rad_s = 1000.0 }\n\
             [finger.controller.fopid]\nanti_windup = { back_calculation = { tracking_time_s = 0.05 } }\n",
            "f",
        )
        .unwrap();
        let p = Proposal::new(&path, &f).unwrap();
        let fo = &p.config.finger[0].controller.fopid;
        assert!(
            format!("{:?}", fo.method).contains("Oustaloup"),
            "{:?}",
            fo.method
        );
        assert!(
            format!("{:?}", fo.anti_windup).contains("0.05"),
            "{:?}",
            fo.anti_windup
        );
        assert_eq!(p.retunes(), vec![(0, "restart")]);

        // A file without the tables: they are created.
        let minimal = "[[finger]]\n[[finger]]\n[[finger]]\n";
        let path2 = dir.path().join("min.toml");
        std::fs::write(&path2, minimal).unwrap();
        let p = Proposal::new(&path2, &Fragment::parse(FRAGMENT, "f").unwrap()).unwrap();
        assert_eq!(p.config.finger[1].controller.fopid.kp, 0.5);
        assert_eq!(p.config.finger[1].stop.null_v, Some(4.8));
    }

    #[test]
    fn a_fragment_with_anything_but_finger_tables_or_a_bad_value_is_refused_naming_it() {
        let e = Fragment::parse("[rt]\npriority = 3\n", "frag.toml").unwrap_err();
        assert!(e.to_string().contains("frag.toml: `rt`"), "{e}");
        let e = Fragment::parse("finger = 3\n", "frag.toml").unwrap_err();
        assert!(e.to_string().contains("`finger`"), "{e}");
        let e =
            Fragment::parse("[[finger]]\n[[finger]]\n[[finger]]\n[[finger]]\n", "f").unwrap_err();
        assert!(e.to_string().contains("4 [[finger]] tables"), "{e}");
        let e = Fragment::parse("[[finger]\n", "f").unwrap_err();
        assert!(matches!(e, ApplyError::FragmentSyntax { .. }), "{e}");
        // A value the daemon refuses: named with its key path, nothing written.
        let dir = tempfile::tempdir().unwrap();
        let path = file(dir.path(), DEFAULT_CONFIG_TOML);
        let f =
            Fragment::parse("[[finger]]\n[finger.controller.fopid]\nlambda = 9.0\n", "f").unwrap();
        let e = Proposal::new(&path, &f).unwrap_err();
        assert!(matches!(e, ApplyError::Merged(_)), "{e}");
        assert!(
            e.to_string().contains("finger[0].controller.fopid.lambda"),
            "{e}"
        );
        assert_eq!(std::fs::read_to_string(&path).unwrap(), DEFAULT_CONFIG_TOML);
    }

    #[test]
    fn an_applied_reload_is_acknowledged_by_the_running_controllers() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(dir.path(), DEFAULT_CONFIG_TOML);
        let p = Proposal::new(&path, &Fragment::parse(FRAGMENT, "f").unwrap()).unwrap();
        let want = serde_json::to_value(&p.config.finger[1].controller).unwrap();
        let mut fake = Fake {
            report: Ok(report(true, None)),
            running: vec![None, Some(want), None],
            reloads: 0,
            seen_text: None,
            path: path.clone(),
        };
        p.apply(&mut fake).unwrap();
        assert_eq!(fake.reloads, 1);
        // The daemon was asked after the new file was in place.
        assert_eq!(fake.seen_text.as_deref(), Some(p.new_text.as_str()));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), p.new_text);
        // A daemon whose finger 1 kept the old controller: not acknowledged, named.
        let p2 = Proposal::new(
            &path,
            &Fragment::parse(
                "[[finger]]\n[[finger]]\n[finger.controller.fopid]\nkp = 0.7\n",
                "f",
            )
            .unwrap(),
        )
        .unwrap();
        let e = p2.apply(&mut fake).unwrap_err();
        assert!(
            e.to_string()
                .contains("finger 1 still runs its previous controller"),
            "{e}"
        );
    }

    #[test]
    fn a_refused_reload_puts_the_previous_file_back_and_says_why() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(dir.path(), DEFAULT_CONFIG_TOML);
        let p = Proposal::new(&path, &Fragment::parse(FRAGMENT, "f").unwrap()).unwrap();
        let mut fake = Fake {
            report: Ok(report(
                false,
                Some("finger[1].controller.fopid.kp = 0.5: nope"),
            )),
            running: vec![None; 3],
            reloads: 0,
            seen_text: None,
            path: path.clone(),
        };
        let e = p.apply(&mut fake).unwrap_err();
        assert!(matches!(e, ApplyError::ReloadRefused { .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("finger[1].controller.fopid.kp = 0.5: nope"),
            "{msg}"
        );
        assert!(msg.contains("previous"), "{msg}");
        assert_eq!(fake.seen_text.as_deref(), Some(p.new_text.as_str()));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), DEFAULT_CONFIG_TOML);
        // An unreachable daemon: the same.
        fake.report = Err("cannot connect".into());
        let e = p.apply(&mut fake).unwrap_err();
        assert!(matches!(e, ApplyError::ReloadFailed { .. }), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), DEFAULT_CONFIG_TOML);
        // No temporary file left behind.
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[test]
    fn a_symlinked_or_changed_config_is_not_written() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let real = file(dir.path(), DEFAULT_CONFIG_TOML);
        let link = dir.path().join("link.toml");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        let p = Proposal::new(&link, &Fragment::parse(FRAGMENT, "f").unwrap()).unwrap();
        let mut fake = Fake {
            report: Ok(report(true, None)),
            running: vec![None; 3],
            reloads: 0,
            seen_text: None,
            path: real.clone(),
        };
        let e = p.apply(&mut fake).unwrap_err();
        assert!(matches!(e, ApplyError::Symlink { .. }), "{e}");
        assert!(e.to_string().contains("symbolic link"), "{e}");
        assert_eq!(fake.reloads, 0);
        assert_eq!(std::fs::read_to_string(&real).unwrap(), DEFAULT_CONFIG_TOML);
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());

        // Edited by someone after the proposal: refused, their edit kept.
        let p = Proposal::new(&real, &Fragment::parse(FRAGMENT, "f").unwrap()).unwrap();
        let edited = DEFAULT_CONFIG_TOML.replacen("priority = 49", "priority = 48", 1);
        std::fs::write(&real, &edited).unwrap();
        let e = p.apply(&mut fake).unwrap_err();
        assert!(matches!(e, ApplyError::Changed { .. }), "{e}");
        assert_eq!(std::fs::read_to_string(&real).unwrap(), edited);

        // The mode is kept.
        std::fs::write(&real, DEFAULT_CONFIG_TOML).unwrap();
        std::fs::set_permissions(&real, std::fs::Permissions::from_mode(0o640)).unwrap();
        let p = Proposal::new(&real, &Fragment::parse(FRAGMENT, "f").unwrap()).unwrap();
        fake.running = vec![
            None,
            serde_json::to_value(&p.config.finger[1].controller).ok(),
            None,
        ];
        p.apply(&mut fake).unwrap();
        let mode = std::fs::metadata(&real).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o640);
    }

    #[test]
    fn fragments_merge_with_the_later_ones_keys_winning() {
        let a = Fragment::parse("[[finger]]\n[finger.stop]\nnull_v = 4.9\n", "a").unwrap();
        let b = Fragment::parse(
            "[[finger]]\n[finger.stop]\nnull_v = 5.1\n[[finger]]\n[finger.controller.fopid]\nkp = 1.0\n",
            "b",
        )
        .unwrap();
        let m = a.merged_with(&b);
        assert_eq!(m.fingers(), vec![0, 1]);
        let again = Fragment::parse(&m.to_toml(), "m").unwrap();
        assert_eq!(again.fingers(), vec![0, 1]);
        assert!(m.to_toml().contains("null_v = 5.1"), "{}", m.to_toml());
    }
}
