//! Every JSON message of a recording against the JSON Schema its channel carries in the file
//! (`/procedure/events`, `/table/state`, `/imu/status`, a unit's `/imu/<name>/status`, …): a recording must
//! conform to its own schemas, which Foxglove and other readers take at their word.

use std::collections::btree_map::Entry;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::SystemTime;

/// What [`check`] found valid: messages per topic.
pub type Checked = BTreeMap<String, usize>;

/// Validates every message on a `json` channel whose schema encoding is `jsonschema` against that schema;
/// the error names the file, topic, message and what does not conform. Returns the messages checked per
/// topic.
pub fn check(path: &Path) -> Result<Checked, String> {
    let at = path.display();
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {at}: {e}"))?;
    let mut validators: BTreeMap<u16, jsonschema::Validator> = BTreeMap::new();
    let mut checked = Checked::new();
    let stream = mcap::MessageStream::new(&bytes).map_err(|e| format!("{at}: not MCAP: {e}"))?;
    for message in stream {
        let m = message.map_err(|e| format!("{at}: {e}"))?;
        let channel = &m.channel;
        let Some(schema) = channel.schema.as_ref() else {
            continue;
        };
        if channel.message_encoding != "json" || schema.encoding != "jsonschema" {
            continue;
        }
        let topic = &channel.topic;
        let v = match validators.entry(channel.id) {
            Entry::Occupied(v) => v.into_mut(),
            Entry::Vacant(slot) => {
                let doc: serde_json::Value = serde_json::from_slice(&schema.data)
                    .map_err(|e| format!("{at}: the schema {} of {topic} is not JSON: {e}", schema.name))?;
                let v = jsonschema::validator_for(&doc)
                    .map_err(|e| format!("{at}: the schema {} of {topic} is not a JSON Schema: {e}", schema.name))?;
                slot.insert(v)
            }
        };
        let value: serde_json::Value = serde_json::from_slice(&m.data)
            .map_err(|e| format!("{at}: {topic} message {} is not JSON: {e}", m.sequence))?;
        let errors: Vec<String> = v
            .iter_errors(&value)
            .map(|e| format!("{e} at `{}`", e.instance_path()))
            .collect();
        if !errors.is_empty() {
            return Err(format!(
                "{at}: {topic} message {value} does not conform to its schema {}: {}",
                schema.name,
                errors.join("; ")
            ));
        }
        *checked.entry(topic.clone()).or_default() += 1;
    }
    Ok(checked)
}

/// A file as it was: its path, length and modification time.
type FileVersion = (PathBuf, u64, Option<SystemTime>);

/// [`check`], failing the test on a message that does not conform. A file already found conforming, and not
/// changed since (same length and modification time), is not read again: a test that records a run and then
/// reads the recording back checks it once.
pub fn assert_conforms(path: &Path) -> Checked {
    static CONFORMING: Mutex<BTreeMap<FileVersion, Checked>> = Mutex::new(BTreeMap::new());
    let key = std::fs::metadata(path)
        .ok()
        .map(|m| (path.to_path_buf(), m.len(), m.modified().ok()));
    let done = |k: &_| CONFORMING.lock().ok().and_then(|m| m.get(k).cloned());
    if let Some(checked) = key.as_ref().and_then(done) {
        return checked;
    }
    let checked = check(path).unwrap_or_else(|e| panic!("{e}"));
    if let (Some(k), Ok(mut m)) = (key, CONFORMING.lock()) {
        m.insert(k, checked.clone());
    }
    checked
}
