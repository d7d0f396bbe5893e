//! The JSON channels `hvs run` records beside the camera and the decisions, their schemas and
//! their messages: `/hvs/latency` (each decision's latency stages), `/hvs/status` (the status
//! line each second) and `/hvs/fault` (each fault the supervisor injected or met). Status and
//! faults take Foxglove's `foxglove.Log` shape, so its Log panel lists them.

use std::fmt::Write as _;

use serde_json::json;

use crate::core::telemetry::DecisionRow;
use crate::io::report::stages::{ACTUATOR_STAGE, STAGES};
use crate::io::telemetry::json_number;

pub const LATENCY_TOPIC: &str = "/hvs/latency";
pub const STATUS_TOPIC: &str = "/hvs/status";
pub const FAULT_TOPIC: &str = "/hvs/fault";

/// `foxglove.Log`'s levels used here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    Info = 2,
    Warning = 3,
}

/// `hvs.Latency`: a decision's number, its frame, what was applied, then each stage (us).
pub fn latency_schema() -> serde_json::Value {
    let number = json!({ "type": ["number", "null"] });
    let mut properties = serde_json::Map::new();
    properties.insert("seq".into(), json!({ "type": "integer" }));
    properties.insert("frame_seq".into(), json!({ "type": "integer" }));
    properties.insert("applied".into(), json!({ "type": "string" }));
    for stage in STAGES.iter().chain(&[
        ACTUATOR_STAGE,
        "capture_to_command",
        "wake_latency",
        "cycle_time",
    ]) {
        properties.insert(format!("{stage}_us"), number.clone());
    }
    json!({ "title": "hvs.Latency", "type": "object", "properties": properties })
}

/// `row`'s latency message (NaN stages, as a hold's, are null).
pub fn latency_json(row: &DecisionRow, text: &mut String) {
    text.clear();
    let applied = row.applied.map_or("none", |m| m.name());
    let _ = write!(
        text,
        "{{\"seq\":{},\"frame_seq\":{},\"applied\":\"{applied}\"",
        row.seq, row.frame_seq
    );
    let values = (row.stages_us.iter().copied()).chain([
        row.command_to_actuator_us,
        row.capture_to_command_us,
        row.wake_latency_us,
        row.cycle_time_us,
    ]);
    let names = (STAGES.iter()).chain(&[
        ACTUATOR_STAGE,
        "capture_to_command",
        "wake_latency",
        "cycle_time",
    ]);
    for (name, value) in names.zip(values) {
        let _ = write!(text, ",\"{name}_us\":");
        json_number(value, text);
    }
    text.push('}');
}

/// `foxglove.Log` as JSON: a stamp, a level, the message, the name of who logged it.
pub fn log_schema() -> serde_json::Value {
    let time = json!({
        "type": "object",
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0 }
        }
    });
    json!({
        "title": "foxglove.Log",
        "type": "object",
        "properties": {
            "timestamp": time,
            "level": { "type": "integer", "minimum": 0, "maximum": 5 },
            "message": { "type": "string" },
            "name": { "type": "string" },
            "file": { "type": "string" },
            "line": { "type": "integer", "minimum": 0 }
        }
    })
}

/// One `foxglove.Log` message at `t_ns` from `name`.
pub fn log_json(t_ns: u64, level: LogLevel, name: &str, message: &str) -> String {
    json!({
        "timestamp": { "sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000 },
        "level": level as u8,
        "message": message,
        "name": name,
        "file": "",
        "line": 0
    })
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::hybrid::MethodId;

    #[test]
    fn a_latency_message_names_every_stage_and_nulls_the_unknown() {
        let row = DecisionRow {
            seq: 7,
            frame_seq: 5,
            applied: Some(MethodId::Dlbvs),
            stages_us: [10.0, 2.0, 900.0, 30.0, 4.0],
            capture_to_command_us: 946.0,
            wake_latency_us: 3.5,
            cycle_time_us: 6.0,
            ..DecisionRow::default()
        };
        let mut text = String::new();
        latency_json(&row, &mut text);
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let schema = latency_schema();
        let fields = schema["properties"].as_object().unwrap();
        assert_eq!(v.as_object().unwrap().len(), fields.len(), "{v}");
        assert!(fields.keys().all(|k| v.get(k).is_some()));
        assert_eq!(
            (v["seq"].as_u64(), v["applied"].as_str()),
            (Some(7), Some("dlbvs"))
        );
        assert_eq!(v["capture_to_command_us"], 946.0);
        assert!(v["command_to_actuator_us"].is_null(), "NaN as null: {v}");
        let log: serde_json::Value = serde_json::from_str(&log_json(
            3_500_000_000,
            LogLevel::Warning,
            "supervisor",
            "kill capture",
        ))
        .unwrap();
        assert_eq!(log["timestamp"]["sec"], 3);
        assert_eq!(log["timestamp"]["nsec"], 500_000_000);
        assert_eq!(log["level"], 3);
    }
}
