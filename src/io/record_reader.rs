//! Reading a control record (`hvs run --record DIR`) back: `record.json`, the inputs and the
//! outputs of each control process's folder (`DIR/control-N`), every line checked.

use std::path::{Path, PathBuf};

use crate::core::control_record::{
    decode_input, Input, LineError, RecordInfo, INPUTS_FILE, OUTPUTS_FILE, SETUP_FILE,
};

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: cannot read")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a record.json")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}, line {line}")]
    Line {
        path: PathBuf,
        line: usize,
        #[source]
        source: LineError,
    },
    #[error("{path}: the record lost {dropped} event(s) while it was written: it cannot replay")]
    Lossy { path: PathBuf, dropped: u64 },
    #[error("{path}: the recording process did not finish it (killed?): it cannot replay whole")]
    Unfinished { path: PathBuf },
    #[error("{path}: no record.json here or in control-*/ below")]
    NoRecord { path: PathBuf },
}

/// One control process's record.
#[derive(Debug, Clone)]
pub struct Record {
    pub dir: PathBuf,
    pub info: RecordInfo,
    pub inputs: Vec<Input>,
    /// The outputs as written while the run went on.
    pub outputs: String,
}

fn read(path: &Path) -> Result<String, RecordError> {
    std::fs::read_to_string(path).map_err(|source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The record folders under `dir`: `dir` itself if it holds a record, else its `control-N`
/// folders in order.
pub fn record_dirs(dir: &Path) -> Result<Vec<PathBuf>, RecordError> {
    if dir.join(SETUP_FILE).is_file() {
        return Ok(vec![dir.to_path_buf()]);
    }
    let entries = std::fs::read_dir(dir).map_err(|source| RecordError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut found: Vec<(u64, PathBuf)> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let n = e
                .file_name()
                .to_str()?
                .strip_prefix("control-")?
                .parse()
                .ok()?;
            e.path().join(SETUP_FILE).is_file().then(|| (n, e.path()))
        })
        .collect();
    found.sort();
    if found.is_empty() {
        return Err(RecordError::NoRecord {
            path: dir.to_path_buf(),
        });
    }
    Ok(found.into_iter().map(|(_, p)| p).collect())
}

/// Loads one record folder; a record that lost events or was not finished is refused.
pub fn load(dir: &Path) -> Result<Record, RecordError> {
    let setup_path = dir.join(SETUP_FILE);
    let info: RecordInfo =
        serde_json::from_str(&read(&setup_path)?).map_err(|source| RecordError::Json {
            path: setup_path.clone(),
            source,
        })?;
    if info.dropped_events > 0 {
        return Err(RecordError::Lossy {
            path: setup_path,
            dropped: info.dropped_events,
        });
    }
    if !info.complete {
        return Err(RecordError::Unfinished { path: setup_path });
    }
    let inputs_path = dir.join(INPUTS_FILE);
    let inputs = read(&inputs_path)?
        .lines()
        .enumerate()
        .map(|(k, l)| {
            decode_input(l).map_err(|source| RecordError::Line {
                path: inputs_path.clone(),
                line: k + 1,
                source,
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Record {
        dir: dir.to_path_buf(),
        info,
        inputs,
        outputs: read(&dir.join(OUTPUTS_FILE))?,
    })
}
