//! `telemetry.csv`: the one definition of the telemetry row's columns. Each column names a field
//! of [`DecisionRow`], how it is written and how it is read back. The lockstep simulator writes
//! [`LOCKSTEP`] (plus `faults` for a fault plan), the runtime writes [`RUNTIME`]; any of them is
//! read back by its header's names, a column missing from a file leaving its field at the
//! default. Floats are written in shortest round-trip form, so the same scenario and seed give
//! a byte-identical file, and they read back to the same bits.

use std::borrow::Cow;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::core::hybrid::{MethodId, Reason};
use crate::core::telemetry::DecisionRow;

/// A file's text could not be read as telemetry; names the file, line and column.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    #[error("{path}: cannot read")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: empty file (no header)")]
    Empty { path: PathBuf },
    #[error("{path}: header lacks column `{column}`")]
    MissingColumn { path: PathBuf, column: &'static str },
    #[error("{path}: line {line}: {fields} fields, expected {expected}")]
    Fields {
        path: PathBuf,
        line: usize,
        fields: usize,
        expected: usize,
    },
    #[error("{path}: line {line}: column `{column}` = `{value}` is not {expected}")]
    Value {
        path: PathBuf,
        line: usize,
        column: &'static str,
        value: String,
        expected: &'static str,
    },
}

/// What the writer and the reader of the `faults` column need: the plan's fault names, bit k
/// of [`DecisionRow::faults`] being fault k.
#[derive(Debug, Clone, Copy, Default)]
pub struct FaultNames<'a>(pub &'a [&'a str]);

/// One column: its name, the kind of its values, how a row writes it, how a value is read into
/// a row (`Err` names what it should have been).
#[derive(Clone, Copy)]
pub struct Column {
    pub name: &'static str,
    pub kind: Kind,
    write: fn(&DecisionRow, FaultNames<'_>, &mut String),
    read: fn(&mut DecisionRow, FaultNames<'_>, &str) -> Result<(), &'static str>,
}

/// What a column's values are, for a reader that types them (JSON, the MCAP decision channel).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A float, an integer or a flag (0 or 1); a float may be NaN.
    Number,
    /// A name or a free text.
    Text,
}

fn num(out: &mut String, v: f64) {
    let _ = write!(out, "{v}");
}

fn int(out: &mut String, v: u64) {
    let _ = write!(out, "{v}");
}

fn flag(out: &mut String, v: bool) {
    out.push(if v { '1' } else { '0' });
}

fn method(out: &mut String, m: Option<MethodId>) {
    out.push_str(m.map_or("none", MethodId::name));
}

fn parse_num(v: &str) -> Result<f64, &'static str> {
    v.parse().map_err(|_| "a number")
}

fn parse_int<T: std::str::FromStr>(v: &str) -> Result<T, &'static str> {
    v.parse().map_err(|_| "an integer")
}

fn parse_flag(v: &str) -> Result<bool, &'static str> {
    match v {
        "0" => Ok(false),
        "1" => Ok(true),
        _ => Err("0 or 1"),
    }
}

fn parse_method(v: &str) -> Result<Option<MethodId>, &'static str> {
    match v {
        "ibvs" => Ok(Some(MethodId::Ibvs)),
        "dlbvs" => Ok(Some(MethodId::Dlbvs)),
        "none" => Ok(None),
        _ => Err("ibvs, dlbvs or none"),
    }
}

fn parse_reason(v: &str) -> Result<Reason, &'static str> {
    let reasons = [
        Reason::Preferred,
        Reason::Fallback,
        Reason::Hold,
        Reason::Stop,
    ];
    reasons
        .into_iter()
        .find(|r| r.name() == v)
        .ok_or("preferred, fallback, hold or stop")
}

/// A column of a float field.
macro_rules! float_column {
    ($name:literal, $($field:tt)+) => {
        Column {
            name: $name,
            kind: Kind::Number,
            write: |r, _, out| num(out, r.$($field)+),
            read: |r, _, v| {
                r.$($field)+ = parse_num(v)?;
                Ok(())
            },
        }
    };
}

/// A column of an integer field.
macro_rules! int_column {
    ($name:literal, $field:ident) => {
        Column {
            name: $name,
            kind: Kind::Number,
            write: |r, _, out| int(out, u64::from(r.$field)),
            read: |r, _, v| {
                r.$field = parse_int(v)?;
                Ok(())
            },
        }
    };
}

/// A column of a flag (0 or 1).
macro_rules! flag_column {
    ($name:literal, $field:ident) => {
        Column {
            name: $name,
            kind: Kind::Number,
            write: |r, _, out| flag(out, r.$field),
            read: |r, _, v| {
                r.$field = parse_flag(v)?;
                Ok(())
            },
        }
    };
}

const ITERATION: Column = int_column!("iteration", iteration);
const SEQ: Column = int_column!("seq", seq);
const T_S: Column = float_column!("t_s", t_s);
const FRAME_SEQ: Column = int_column!("frame_seq", frame_seq);
const Q1: Column = float_column!("q1_mm", q_mm[0]);
const Q2: Column = float_column!("q2_mm", q_mm[1]);
const DQ1: Column = float_column!("dq1_mm", dq_mm[0]);
const DQ2: Column = float_column!("dq2_mm", dq_mm[1]);
/// The runtime's plant pose is its rest pose: it is read into both.
const Q1_PLANT: Column = Column {
    name: "q1_plant_mm",
    kind: Kind::Number,
    write: |r, _, out| num(out, r.q_plant_mm[0]),
    read: |r, _, v| {
        r.q_plant_mm[0] = parse_num(v)?;
        r.q_rest_mm[0] = r.q_plant_mm[0];
        Ok(())
    },
};
const Q2_PLANT: Column = Column {
    name: "q2_plant_mm",
    kind: Kind::Number,
    write: |r, _, out| num(out, r.q_plant_mm[1]),
    read: |r, _, v| {
        r.q_plant_mm[1] = parse_num(v)?;
        r.q_rest_mm[1] = r.q_plant_mm[1];
        Ok(())
    },
};
const SAD: Column = float_column!("sad", sad);
const FEATURES_FOUND: Column = flag_column!("features_found", features_found);
const FEATURE_ERROR: Column = float_column!("feature_error_px", feature_error_px);
const LIGHT: Column = float_column!("light_intensity", light_intensity);
const OCCLUDED: Column = flag_column!("occluded", occluded);
const PREFERRED: Column = Column {
    name: "preferred",
    kind: Kind::Text,
    write: |r, _, out| out.push_str(r.preferred.name()),
    read: |r, _, v| {
        r.preferred = parse_method(v)?.ok_or("ibvs or dlbvs")?;
        Ok(())
    },
};
const APPLIED: Column = Column {
    name: "applied",
    kind: Kind::Text,
    write: |r, _, out| method(out, r.applied),
    read: |r, _, v| {
        r.applied = parse_method(v)?;
        Ok(())
    },
};
const REASON: Column = Column {
    name: "reason",
    kind: Kind::Text,
    write: |r, _, out| out.push_str(r.reason.name()),
    read: |r, _, v| {
        r.reason = parse_reason(v)?;
        Ok(())
    },
};
const DETAIL: Column = Column {
    name: "detail",
    kind: Kind::Text,
    write: |r, _, out| out.push_str(&r.detail),
    read: |r, _, v| {
        r.detail = Cow::Owned(v.to_string());
        Ok(())
    },
};
/// The plan's faults that hit the row's frame, by name, joined by `+`.
const FAULTS: Column = Column {
    name: "faults",
    kind: Kind::Text,
    write: |r, names, out| {
        let hit = names
            .0
            .iter()
            .enumerate()
            .filter(|(k, _)| r.faults & (1 << k) != 0);
        for (i, (_, n)) in hit.enumerate() {
            if i > 0 {
                out.push('+');
            }
            out.push_str(n);
        }
    },
    // Without the plan's names (a file read on its own) the names cannot be numbered: left out.
    read: |r, names, v| {
        r.faults = 0;
        if names.0.is_empty() {
            return Ok(());
        }
        for name in v.split('+').filter(|n| !n.is_empty()) {
            let k = names
                .0
                .iter()
                .position(|n| *n == name)
                .ok_or("a fault of the plan")?;
            r.faults |= 1 << k;
        }
        Ok(())
    },
};
const CAPTURE_TO_DECISION: Column = float_column!("capture_to_decision_ms", capture_to_decision_ms);
const TOTAL_MISSES: Column = int_column!("total_misses", total_misses);
const WAKE_LATENCY: Column = float_column!("wake_latency_us", wake_latency_us);
const CYCLE_TIME: Column = float_column!("cycle_time_us", cycle_time_us);
const Q1_MEASURED: Column = float_column!("q1_measured_mm", q_measured_mm[0]);
const Q2_MEASURED: Column = float_column!("q2_measured_mm", q_measured_mm[1]);
const SERVO_HOLDING: Column = flag_column!("servo_holding", servo_holding);
const CAPTURE_US: Column = float_column!("capture_us", stages_us[0]);
const HOP_US: Column = float_column!("hop_us", stages_us[1]);
const ESTIMATE_US: Column = float_column!("estimate_us", stages_us[2]);
const WAIT_US: Column = float_column!("wait_us", stages_us[3]);
const DECIDE_US: Column = float_column!("decide_us", stages_us[4]);
const CAPTURE_TO_COMMAND: Column = float_column!("capture_to_command_us", capture_to_command_us);
const COMMAND_TO_ACTUATOR: Column = float_column!("command_to_actuator_us", command_to_actuator_us);
const OVERRUNS: Column = int_column!("overruns", overruns);
const SIGMA_IBVS1: Column = float_column!("sigma_ibvs1_mm", noise_sigma_mm[0][0]);
const SIGMA_IBVS2: Column = float_column!("sigma_ibvs2_mm", noise_sigma_mm[0][1]);
const SIGMA_DLBVS1: Column = float_column!("sigma_dlbvs1_mm", noise_sigma_mm[1][0]);
const SIGMA_DLBVS2: Column = float_column!("sigma_dlbvs2_mm", noise_sigma_mm[1][1]);
const BAND_IBVS1: Column = float_column!("band_ibvs1", band_factor[0][0]);
const BAND_IBVS2: Column = float_column!("band_ibvs2", band_factor[0][1]);
const BAND_DLBVS1: Column = float_column!("band_dlbvs1", band_factor[1][0]);
const BAND_DLBVS2: Column = float_column!("band_dlbvs2", band_factor[1][1]);

/// The noise bands' columns, last in both files.
const BANDS: [Column; 8] = [
    SIGMA_IBVS1,
    SIGMA_IBVS2,
    SIGMA_DLBVS1,
    SIGMA_DLBVS2,
    BAND_IBVS1,
    BAND_IBVS2,
    BAND_DLBVS1,
    BAND_DLBVS2,
];

/// The lockstep simulator's columns (DESIGN.md "Metrics and reports"), in file order.
pub const LOCKSTEP: &[Column] = &LOCKSTEP_COLUMNS;

const LOCKSTEP_COLUMNS: [Column; 26] = concat(
    [
        ITERATION,
        T_S,
        FRAME_SEQ,
        Q1,
        Q2,
        Q1_PLANT,
        Q2_PLANT,
        DQ1,
        DQ2,
        SAD,
        FEATURES_FOUND,
        FEATURE_ERROR,
        LIGHT,
        OCCLUDED,
        PREFERRED,
        APPLIED,
        REASON,
        DETAIL,
    ],
    BANDS,
);

/// The lockstep's columns of a fault plan's run: a last column names the faults of each row.
pub const LOCKSTEP_WITH_FAULTS: &[Column] = &concat::<26, 1, 27>(LOCKSTEP_COLUMNS, [FAULTS]);

/// `a` then `b` (`N` = A + B, checked when the constant is evaluated).
const fn concat<const A: usize, const B: usize, const N: usize>(
    a: [Column; A],
    b: [Column; B],
) -> [Column; N] {
    assert!(A + B == N && A > 0);
    let mut out = [a[0]; N];
    let mut k = 0;
    while k < N {
        out[k] = if k < A { a[k] } else { b[k - A] };
        k += 1;
    }
    out
}

/// The runtime's columns (`hvs run`), in file order.
pub const RUNTIME: &[Column] = &concat::<29, 8, 37>(
    [
        SEQ,
        T_S,
        FRAME_SEQ,
        CAPTURE_TO_DECISION,
        Q1,
        Q2,
        DQ1,
        DQ2,
        SAD,
        FEATURES_FOUND,
        PREFERRED,
        APPLIED,
        REASON,
        TOTAL_MISSES,
        WAKE_LATENCY,
        CYCLE_TIME,
        Q1_PLANT,
        Q2_PLANT,
        Q1_MEASURED,
        Q2_MEASURED,
        SERVO_HOLDING,
        CAPTURE_US,
        HOP_US,
        ESTIMATE_US,
        WAIT_US,
        DECIDE_US,
        CAPTURE_TO_COMMAND,
        COMMAND_TO_ACTUATOR,
        OVERRUNS,
    ],
    BANDS,
);

/// Every column any file has, for the reader.
const ALL: &[&[Column]] = &[LOCKSTEP_WITH_FAULTS, RUNTIME];

/// The header line of `columns` (no newline).
pub fn header(columns: &[Column]) -> String {
    columns.iter().map(|c| c.name).collect::<Vec<_>>().join(",")
}

/// One line of `columns` for `row`, with its newline.
pub fn line(columns: &[Column], row: &DecisionRow, faults: FaultNames<'_>, out: &mut String) {
    for (i, c) in columns.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        (c.write)(row, faults, out);
    }
    out.push('\n');
}

/// One row of `columns` as the fields of a JSON object (`"name":value,...`, no braces),
/// appended to `out`: the values of its CSV line, numbers as written there (NaN and infinities
/// as `null`), names and texts as strings.
pub fn json_fields(
    columns: &[Column],
    row: &DecisionRow,
    faults: FaultNames<'_>,
    out: &mut String,
) {
    let mut cell = String::with_capacity(32);
    for (i, c) in columns.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        json_string(c.name, out);
        out.push(':');
        cell.clear();
        (c.write)(row, faults, &mut cell);
        match c.kind {
            Kind::Number if matches!(cell.as_str(), "NaN" | "inf" | "-inf") => out.push_str("null"),
            Kind::Number => out.push_str(&cell),
            Kind::Text => json_string(&cell, out),
        }
    }
}

/// A float as a JSON number (shortest round-trip form; NaN and infinities as `null`).
pub fn json_number(v: f64, out: &mut String) {
    if v.is_finite() {
        let _ = write!(out, "{v}");
    } else {
        out.push_str("null");
    }
}

/// The JSON Schema of [`json_fields`]' objects for `columns` (MCAP's `jsonschema` encoding).
pub fn json_schema(columns: &[Column], title: &str) -> serde_json::Value {
    let properties: serde_json::Map<String, serde_json::Value> = columns
        .iter()
        .map(|c| {
            let ty = match c.kind {
                Kind::Number => serde_json::json!(["number", "null"]),
                Kind::Text => serde_json::json!("string"),
            };
            (c.name.to_string(), serde_json::json!({ "type": ty }))
        })
        .collect();
    serde_json::json!({
        "title": title,
        "type": "object",
        "properties": properties,
        "required": columns.iter().map(|c| c.name).collect::<Vec<_>>(),
    })
}

/// `s` as a JSON string, quoted and escaped.
fn json_string(s: &str, out: &mut String) {
    out.push('"');
    for ch in s.chars() {
        match ch {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

/// A whole file of `columns`: the header, then one line per row.
pub fn csv(columns: &[Column], rows: &[DecisionRow], faults: FaultNames<'_>) -> String {
    let mut out = String::with_capacity(rows.len() * 160 + 256);
    out.push_str(&header(columns));
    out.push('\n');
    for r in rows {
        line(columns, r, faults, &mut out);
    }
    out
}

/// Reads telemetry text of any of the files' column sets by its header's names; `required`
/// columns must be there, as must `preferred`, `applied` and `reason` (every file has them).
/// Errors name the file, line and column.
pub fn parse(
    path: &Path,
    text: &str,
    required: &[&'static str],
    faults: FaultNames<'_>,
) -> Result<Vec<DecisionRow>, TelemetryError> {
    let mut lines = text.lines();
    let head = lines.next().ok_or_else(|| TelemetryError::Empty {
        path: path.to_path_buf(),
    })?;
    let names: Vec<&str> = head.split(',').collect();
    for &column in required.iter().chain(&["preferred", "applied", "reason"]) {
        if !names.contains(&column) {
            return Err(TelemetryError::MissingColumn {
                path: path.to_path_buf(),
                column,
            });
        }
    }
    // Each field of the header: its column (None: a column this build does not know).
    let columns: Vec<Option<&Column>> = names
        .iter()
        .map(|n| ALL.iter().flat_map(|set| set.iter()).find(|c| c.name == *n))
        .collect();
    let mut rows = Vec::new();
    for (n, text_line) in lines.enumerate() {
        let line = n + 2;
        let fields: Vec<&str> = text_line.split(',').collect();
        if fields.len() != names.len() {
            return Err(TelemetryError::Fields {
                path: path.to_path_buf(),
                line,
                fields: fields.len(),
                expected: names.len(),
            });
        }
        let mut row = DecisionRow::default();
        for (c, value) in columns.iter().zip(&fields) {
            let Some(c) = c else { continue };
            (c.read)(&mut row, faults, value).map_err(|expected| TelemetryError::Value {
                path: path.to_path_buf(),
                line,
                column: c.name,
                value: (*value).to_string(),
                expected,
            })?;
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Reads `path` (see [`parse`]).
pub fn read(
    path: &Path,
    required: &[&'static str],
    faults: FaultNames<'_>,
) -> Result<Vec<DecisionRow>, TelemetryError> {
    let text = std::fs::read_to_string(path).map_err(|source| TelemetryError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse(path, &text, required, faults)
}
