//! Config fragments: partial daemon configurations that tools propose (`tpg-sim tune --plant`
//! writes one with the tuned controller keys; `tpgctl commission` adds the checks' null voltage
//! and pressure offsets), merged into a configuration file's text.
//!
//! A fragment is a TOML document holding only `[[finger]]` tables, at most one per finger in
//! finger order (wire order), each carrying just the keys to change, in the daemon's schema
//! ([`FingerConfig`](crate::finger::FingerConfig)):
//!
//! ```toml
//! [[finger]]            # finger 0: unchanged
//!
//! [[finger]]            # finger 1
//! [finger.controller.fopid]
//! kp = 0.42
//! ```
//!
//! [`merge`] writes each fragment key into the file's matching `[[finger]]` table (tables are
//! merged key by key, values replaced), keeping the file's comments, layout and every other
//! key; [`check`] also parses and validates the result as the daemon would load it.

use toml_edit::{DocumentMut, Item, TableLike};

use super::{CheckedConfig, Config, ConfigError};
use crate::protocol::FINGERS;

/// Why a fragment cannot be merged, naming the file and the key.
#[derive(Debug, thiserror::Error)]
pub enum FragmentError {
    /// The fragment or the configuration is not valid TOML.
    #[error("{origin}: {message}")]
    Parse {
        /// Where the text came from.
        origin: String,
        /// The parser's message (line, column).
        message: String,
    },
    /// The fragment holds something other than up to three `[[finger]]` tables.
    #[error("{origin}: {key}: {reason}")]
    Shape {
        /// Where the fragment came from.
        origin: String,
        /// The offending key path (`rt`, `finger`, `finger[3]`).
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// The merged configuration is rejected by the daemon's own checks.
    #[error("{fragment} merged into {base}: {source}")]
    Config {
        /// The fragment's origin.
        fragment: String,
        /// The configuration's origin.
        base: String,
        /// The daemon's verdict (names the key path); boxed, it is large.
        #[source]
        source: Box<ConfigError>,
    },
}

fn parse(text: &str, origin: &str) -> Result<DocumentMut, FragmentError> {
    text.parse::<DocumentMut>()
        .map_err(|e| FragmentError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })
}

/// Writes every key of `from` into `into`: tables merged key by key, anything else replaced.
fn merge_table(into: &mut dyn TableLike, from: &dyn TableLike) {
    for (key, item) in from.iter() {
        let sub = item.as_table_like();
        match (into.get_mut(key).and_then(Item::as_table_like_mut), sub) {
            (Some(dst), Some(src)) => merge_table(dst, src),
            _ => {
                // A table taken from the fragment would keep the fragment's position and land
                // wherever that number falls in the file; a fresh one is written after its
                // parent.
                let item = match item.as_table() {
                    Some(t) => Item::Table(unpositioned(t)),
                    None => item.clone(),
                };
                into.insert(key, item);
            }
        }
    }
}

/// A copy of `t` (and its sub-tables) without positions.
fn unpositioned(t: &toml_edit::Table) -> toml_edit::Table {
    let mut out = toml_edit::Table::new();
    out.set_implicit(t.is_implicit());
    for (key, item) in t.iter() {
        let item = match item.as_table() {
            Some(sub) => Item::Table(unpositioned(sub)),
            None => item.clone(),
        };
        out.insert(key, item);
    }
    out
}

/// The fragment's `[[finger]]` tables, checked for shape (only `finger`, an array of at most
/// [`FINGERS`] tables).
fn finger_tables<'d>(
    doc: &'d DocumentMut,
    origin: &str,
) -> Result<Vec<&'d toml_edit::Table>, FragmentError> {
    let shape = |key: &str, reason: String| FragmentError::Shape {
        origin: origin.to_string(),
        key: key.to_string(),
        reason,
    };
    for (key, _) in doc.iter() {
        if key != "finger" {
            return Err(shape(
                key,
                "a config fragment holds only [[finger]] tables".into(),
            ));
        }
    }
    let Some(item) = doc.get("finger") else {
        return Ok(Vec::new());
    };
    let Some(array) = item.as_array_of_tables() else {
        return Err(shape(
            "finger",
            "expected [[finger]] tables, one per finger in finger order".into(),
        ));
    };
    if array.len() > FINGERS {
        return Err(shape(
            &format!("finger[{FINGERS}]"),
            format!(
                "{} [[finger]] tables: the gripper has {FINGERS} fingers",
                array.len()
            ),
        ));
    }
    Ok(array.iter().collect())
}

/// The configuration text `base` with the fragment merged in (module docs), comments and layout
/// kept. `base` must have a `[[finger]]` table for every finger the fragment writes to.
pub fn merge(
    base: &str,
    base_origin: &str,
    fragment: &str,
    fragment_origin: &str,
) -> Result<String, FragmentError> {
    let frag = parse(fragment, fragment_origin)?;
    let tables = finger_tables(&frag, fragment_origin)?;
    let mut doc = parse(base, base_origin)?;
    let fingers = doc.get_mut("finger").and_then(Item::as_array_of_tables_mut);
    let Some(fingers) = fingers else {
        return Err(FragmentError::Shape {
            origin: base_origin.to_string(),
            key: "finger".into(),
            reason: "no [[finger]] tables to merge the fragment into".into(),
        });
    };
    for (i, t) in tables.iter().enumerate() {
        let Some(dst) = fingers.get_mut(i) else {
            return Err(FragmentError::Shape {
                origin: base_origin.to_string(),
                key: format!("finger[{i}]"),
                reason: format!(
                    "the fragment changes finger {i} but the file has only {} [[finger]] tables",
                    fingers.len()
                ),
            });
        };
        merge_table(dst, *t);
    }
    Ok(doc.to_string())
}

/// [`merge`], then the daemon's parse and validation of the result ([`Config::load_str`]):
/// the merged text and the configuration it loads to.
pub fn check(
    base: &str,
    base_origin: &str,
    fragment: &str,
    fragment_origin: &str,
) -> Result<(String, CheckedConfig), FragmentError> {
    let merged = merge(base, base_origin, fragment, fragment_origin)?;
    let origin = format!("{base_origin} + {fragment_origin}");
    let config = Config::load_str(&merged, &origin).map_err(|source| FragmentError::Config {
        fragment: fragment_origin.to_string(),
        base: base_origin.to_string(),
        source: Box::new(source),
    })?;
    Ok((merged, config))
}
