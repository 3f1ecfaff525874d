//! Starting or resuming a training session in a run folder, the same way for the core, CBEM and
//! the fine-tuning: a resumed run continues from its newest complete checkpoint with the
//! optimizer state it had; a fresh run refuses a folder that already holds one.

use crate::error::{Error, Result};
use crate::optim::{Adam, AdamConfig};
use crate::run::folder::{files, load_weights, RunFolder};
use candle_nn::VarMap;
use cbem_nn::init::named_vars;
use serde::{de::DeserializeOwned, Serialize};
use std::fs::File;
use std::io::Write;
use std::path::PathBuf;

/// The append-only JSONL training log of a run.
pub struct Log {
    file: File,
    path: PathBuf,
}

impl Log {
    /// Appends one JSON object as a line.
    pub fn line(&mut self, v: &serde_json::Value) -> Result<()> {
        writeln!(self.file, "{v}").map_err(|e| Error::io(&self.path, e))
    }
}

/// A training session: where it starts and the state it starts from.
pub struct Session {
    /// The run folder.
    pub folder: RunFolder,
    /// Steps already done (0 for a fresh run).
    pub start: usize,
    /// Training seconds of the earlier sessions.
    pub train_secs: f64,
    /// The optimizer, with its restored state on resume.
    pub adam: Adam,
    /// Whether this session continues an earlier one.
    pub resumed: bool,
    /// The log, open for appending.
    pub log: Log,
}

/// How [`open`] may start.
pub struct Start<'a, C> {
    /// The run's configuration, written to `config.json`.
    pub config: &'a C,
    /// Continue from the newest checkpoint when there is one.
    pub resume: bool,
    /// Checks a saved configuration against this one on resume: `Err(what)` names the part that
    /// changed (the run is refused).
    pub same: &'a dyn Fn(&C) -> std::result::Result<(), &'static str>,
}

/// Opens the run in `folder` (which must exist) for training the variables of `vm`. On resume
/// the newest checkpoint's weights and optimizer state are loaded and the log is cut back to it;
/// otherwise `init` sets the starting weights and the log starts empty. Either way the
/// configuration is (re)written last, so a refused start changes nothing.
pub fn open<C: Serialize + DeserializeOwned>(
    folder: &RunFolder,
    start: Start<'_, C>,
    vm: &mut VarMap,
    init: impl FnOnce(&VarMap) -> Result<()>,
) -> Result<Session> {
    let log_path = folder.path(files::LOG);
    let (step, secs, adam, resumed);
    if start.resume && folder.has_checkpoint() {
        let saved: C = folder.config()?;
        (start.same)(&saved).map_err(|what| Error::ConfigChanged {
            dir: folder.dir().to_path_buf(),
            what,
        })?;
        let latest = folder.latest()?;
        load_weights(vm, &folder.path(&latest.weights))?;
        let mut a = Adam::named(named_vars(vm), AdamConfig::default())?;
        a.load_state(&folder.path(&latest.optim))?;
        folder.truncate_log(latest.step)?;
        (step, secs, adam, resumed) = (latest.step, latest.train_secs, a, true);
    } else {
        if folder.has_checkpoint() {
            return Err(Error::RunExists {
                dir: folder.dir().to_path_buf(),
            });
        }
        init(vm)?;
        let a = Adam::named(named_vars(vm), AdamConfig::default())?;
        let _ = std::fs::remove_file(&log_path);
        (step, secs, adam, resumed) = (0, 0.0, a, false);
    }
    folder.save_config(start.config)?;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| Error::io(&log_path, e))?;
    Ok(Session {
        folder: folder.clone(),
        start: step,
        train_secs: secs,
        adam,
        resumed,
        log: Log {
            file,
            path: log_path,
        },
    })
}
