//! MCAP recordings of a run, on the `mcap` crate (MCAP is the ROS 2 bag default and what
//! Foxglove opens natively; DESIGN.md "Lab recordings"). Channels, each with its schema:
//!
//! - `/camera/image`: the frames as taken, `foxglove.RawImage` (protobuf, `rgb8`), stamped with
//!   their capture time; `--mcap-frames` keeps every frame, every Nth or none, and the file's
//!   `hvs` metadata record says which.
//! - `/hvs/decision`: every decision's telemetry row, JSON (`hvs.Decision`: the columns of the
//!   run's telemetry.csv with the same values, NaN as null), stamped with the decision's time,
//!   with `t_decision_ns`, the decided frame's `t_capture_ns` and the target `q*`
//!   (`q1_target_mm`, `q2_target_mm`) in the message beside the row.
//!
//! `hvs run` adds JSON channels of its own ([`Recording::add_json_channel`], `channels`):
//! `/hvs/latency`, `/hvs/status` and `/hvs/fault`.
//!
//! Every stamp is on the run's one clock (the lockstep's simulated time, `hvs run`'s
//! CLOCK_MONOTONIC). Uncompressed (the
//! crate's zstd and lz4 are C builds, left off), chunked, with the summary and indexes Foxglove
//! seeks by.

pub mod channels;
mod protobuf;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::core::telemetry::DecisionRow;
use crate::io::telemetry::{self, Column, FaultNames};

pub use protobuf::raw_image_descriptor_set;

/// The camera's channel and frame.
pub const CAMERA_TOPIC: &str = "/camera/image";
pub const CAMERA_FRAME_ID: &str = "camera";
/// The decisions' channel.
pub const DECISION_TOPIC: &str = "/hvs/decision";

/// Which frames a recording keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSelection {
    Every,
    /// Frames 1, 1 + N, 1 + 2N, ... of the run (counted as taken).
    EveryNth(u32),
    None,
}

impl FrameSelection {
    /// `every`, `none` or N (a positive integer).
    pub fn parse(text: &str) -> Result<Self, String> {
        match text.trim() {
            "every" => Ok(Self::Every),
            "none" => Ok(Self::None),
            n => match n.parse::<u32>() {
                Ok(1) => Ok(Self::Every),
                Ok(n) if n > 1 => Ok(Self::EveryNth(n)),
                _ => Err(format!(
                    "`{text}`: expected every, none or a positive count N"
                )),
            },
        }
    }

    /// Whether the `k`-th frame taken (0-based) is kept.
    pub fn keeps(self, k: u64) -> bool {
        match self {
            Self::Every => true,
            Self::EveryNth(n) => k.is_multiple_of(u64::from(n)),
            Self::None => false,
        }
    }

    /// How the file's metadata names it.
    pub fn describe(self) -> String {
        match self {
            Self::Every => "every".into(),
            Self::EveryNth(n) => format!("every {n}th, from the first"),
            Self::None => "none".into(),
        }
    }
}

/// A recording could not be written; names the file.
#[derive(Debug, thiserror::Error)]
pub enum McapError {
    #[error("{path}: cannot create")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: writing the {what}")]
    Write {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: ::mcap::McapError,
    },
}

/// What a decision's message carries beside its telemetry row: when it was taken, when its
/// frame was captured (the decision's time when it decided none), and the target it servoes to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecisionStamps {
    pub t_decision_ns: u64,
    pub t_capture_ns: u64,
    pub target_q_mm: [f64; 2],
}

/// A JSON channel added to a recording ([`Recording::add_json_channel`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JsonChannel(usize);

/// An MCAP file being written.
pub struct Recording {
    writer: ::mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    columns: &'static [Column],
    faults: Vec<&'static str>,
    frames: FrameSelection,
    camera: u16,
    decision: u16,
    /// The last frame's number (the camera's count).
    frames_taken: u64,
    /// The decisions' next message's sequence number.
    decision_seq: u32,
    /// The channels added after the camera's and the decisions': id and next sequence number.
    json: Vec<(u16, u32)>,
    /// Reused message buffers.
    image: Vec<u8>,
    text: String,
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

impl Recording {
    /// Creates `path` with the camera's and the decisions' channels; `columns` are the run's
    /// telemetry columns (`faults`: the plan's fault names for the `faults` column), `about`
    /// goes into the file's `hvs` metadata record beside the frame selection.
    pub fn create(
        path: &Path,
        columns: &'static [Column],
        faults: Vec<&'static str>,
        frames: FrameSelection,
        about: BTreeMap<String, String>,
    ) -> Result<Self, McapError> {
        let file = File::create(path).map_err(|source| McapError::Create {
            path: path.to_path_buf(),
            source,
        })?;
        let err = |what| {
            move |source| McapError::Write {
                path: path.to_path_buf(),
                what,
                source,
            }
        };
        let options = ::mcap::WriteOptions::new().compression(None).profile("");
        let mut writer = options
            .create(BufWriter::new(file))
            .map_err(err("header"))?;
        let image_schema = writer
            .add_schema(
                "foxglove.RawImage",
                "protobuf",
                &protobuf::raw_image_descriptor_set(),
            )
            .map_err(err("camera schema"))?;
        let no_metadata = BTreeMap::new();
        let camera = writer
            .add_channel(image_schema, CAMERA_TOPIC, "protobuf", &no_metadata)
            .map_err(err("camera channel"))?;
        let decision_schema = writer
            .add_schema(
                "hvs.Decision",
                "jsonschema",
                decision_schema(columns).as_bytes(),
            )
            .map_err(err("decision schema"))?;
        let decision = writer
            .add_channel(decision_schema, DECISION_TOPIC, "json", &no_metadata)
            .map_err(err("decision channel"))?;
        let mut metadata = about;
        metadata.insert("frames".into(), frames.describe());
        writer
            .write_metadata(&::mcap::records::Metadata {
                name: "hvs".into(),
                metadata,
            })
            .map_err(err("metadata"))?;
        Ok(Self {
            writer,
            path: path.to_path_buf(),
            columns,
            faults,
            frames,
            camera,
            decision,
            frames_taken: 0,
            decision_seq: 1,
            json: Vec::new(),
            image: Vec::new(),
            text: String::new(),
        })
    }

    /// The camera took an RGB8 frame at `t_capture_ns` (the next of the run): written if the
    /// selection keeps it.
    pub fn frame(
        &mut self,
        t_capture_ns: u64,
        width_px: u32,
        height_px: u32,
        rgb: &[u8],
    ) -> Result<(), McapError> {
        let seq = self.frames_taken + 1;
        self.frame_numbered(seq, t_capture_ns, width_px, height_px, rgb)
    }

    /// The camera's frame `seq` (1-based, as the camera numbers them), taken at `t_capture_ns`:
    /// written, with `seq` as its message's sequence number, if the selection keeps it.
    pub fn frame_numbered(
        &mut self,
        seq: u64,
        t_capture_ns: u64,
        width_px: u32,
        height_px: u32,
        rgb: &[u8],
    ) -> Result<(), McapError> {
        self.frames_taken = seq;
        if !self.frames.keeps(seq.saturating_sub(1)) {
            return Ok(());
        }
        protobuf::raw_image_rgb8(
            t_capture_ns,
            CAMERA_FRAME_ID,
            width_px,
            height_px,
            rgb,
            &mut self.image,
        );
        let mut sequence = u32::try_from(seq).unwrap_or(u32::MAX);
        let channel = (self.camera, &mut sequence);
        write_message(
            &mut self.writer,
            &self.path,
            channel,
            t_capture_ns,
            &self.image,
            "frame",
        )
    }

    /// A decision, with its stamps.
    pub fn decision(
        &mut self,
        row: &DecisionRow,
        stamps: &DecisionStamps,
    ) -> Result<(), McapError> {
        let DecisionStamps {
            t_decision_ns,
            t_capture_ns,
            target_q_mm: [t1, t2],
        } = *stamps;
        let text = &mut self.text;
        text.clear();
        let _ = write!(
            text,
            "{{\"t_decision_ns\":{t_decision_ns},\"t_capture_ns\":{t_capture_ns},\"q1_target_mm\":"
        );
        telemetry::json_number(t1, text);
        text.push_str(",\"q2_target_mm\":");
        telemetry::json_number(t2, text);
        text.push(',');
        telemetry::json_fields(self.columns, row, FaultNames(&self.faults), text);
        text.push('}');
        let channel = (self.decision, &mut self.decision_seq);
        write_message(
            &mut self.writer,
            &self.path,
            channel,
            t_decision_ns,
            self.text.as_bytes(),
            "decision",
        )
    }

    /// Adds a channel `topic` of JSON messages, `schema` (a JSON Schema) named `schema_name`.
    pub fn add_json_channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema: &serde_json::Value,
    ) -> Result<JsonChannel, McapError> {
        let err = |what| {
            let path = self.path.clone();
            move |source| McapError::Write { path, what, source }
        };
        let text = schema.to_string();
        let schema_id = (self.writer)
            .add_schema(schema_name, "jsonschema", text.as_bytes())
            .map_err(err("schema"))?;
        let id = (self.writer)
            .add_channel(schema_id, topic, "json", &BTreeMap::new())
            .map_err(err("channel"))?;
        self.json.push((id, 1));
        Ok(JsonChannel(self.json.len() - 1))
    }

    /// One JSON message (`text`, an object as the channel's schema says) on `channel` at `t_ns`.
    pub fn json(&mut self, channel: JsonChannel, t_ns: u64, text: &str) -> Result<(), McapError> {
        let (id, seq) = &mut self.json[channel.0];
        write_message(
            &mut self.writer,
            &self.path,
            (*id, seq),
            t_ns,
            text.as_bytes(),
            "message",
        )
    }

    /// A metadata record `name` (e.g. what the recorder counted, at the end).
    pub fn metadata(
        &mut self,
        name: &str,
        metadata: BTreeMap<String, String>,
    ) -> Result<(), McapError> {
        let record = ::mcap::records::Metadata {
            name: name.into(),
            metadata,
        };
        (self.writer)
            .write_metadata(&record)
            .map_err(|source| McapError::Write {
                path: self.path.clone(),
                what: "metadata",
                source,
            })
    }

    /// Writes the summary, the indexes and the footer.
    pub fn finish(mut self) -> Result<(), McapError> {
        self.writer
            .finish()
            .map(|_| ())
            .map_err(|source| McapError::Write {
                path: self.path.clone(),
                what: "summary and footer",
                source,
            })
    }
}

/// One message on `channel` (its id, and its next sequence number, counted up), logged at `t_ns`.
fn write_message(
    writer: &mut ::mcap::Writer<BufWriter<File>>,
    path: &Path,
    (channel_id, sequence): (u16, &mut u32),
    t_ns: u64,
    data: &[u8],
    what: &'static str,
) -> Result<(), McapError> {
    let header = ::mcap::records::MessageHeader {
        channel_id,
        sequence: *sequence,
        log_time: t_ns,
        publish_time: t_ns,
    };
    *sequence += 1;
    writer
        .write_to_known_channel(&header, data)
        .map_err(|source| McapError::Write {
            path: path.to_path_buf(),
            what,
            source,
        })
}

/// The decisions' JSON Schema: the stamps, then the telemetry columns.
fn decision_schema(columns: &[Column]) -> String {
    let mut schema = telemetry::json_schema(columns, "hvs.Decision");
    let stamp = serde_json::json!({ "type": "integer", "minimum": 0 });
    schema["properties"]["t_decision_ns"] = stamp.clone();
    schema["properties"]["t_capture_ns"] = stamp;
    for t in ["q1_target_mm", "q2_target_mm"] {
        schema["properties"][t] = serde_json::json!({ "type": "number" });
    }
    schema.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_reads_back_with_the_crates_reader() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run.mcap");
        let about = BTreeMap::from([("scenario".to_string(), "test".to_string())]);
        let mut rec = Recording::create(
            &path,
            telemetry::LOCKSTEP,
            Vec::new(),
            FrameSelection::EveryNth(2),
            about,
        )
        .unwrap();
        let rgb = [9u8; 4 * 2 * 3];
        for k in 0..5u64 {
            rec.frame(k * 1000, 4, 2, &rgb).unwrap();
            let row = DecisionRow {
                iteration: k as u32 + 1,
                sad: 0.5,
                ..DecisionRow::default()
            };
            let stamps = DecisionStamps {
                t_decision_ns: k * 1000 + 10,
                t_capture_ns: k * 1000,
                target_q_mm: [1.0, -2.0],
            };
            rec.decision(&row, &stamps).unwrap();
        }
        rec.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let mut by_topic: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
        for m in ::mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert!(m.channel.schema.is_some(), "{}", m.channel.topic);
            by_topic
                .entry(m.channel.topic.clone())
                .or_default()
                .push((m.log_time, m.data.to_vec()));
        }
        let frames = &by_topic[CAMERA_TOPIC];
        assert_eq!(
            frames.iter().map(|f| f.0).collect::<Vec<_>>(),
            [0, 2000, 4000]
        );
        assert!(frames[0].1.ends_with(&rgb));
        let decisions = &by_topic[DECISION_TOPIC];
        assert_eq!(decisions.len(), 5);
        let d: serde_json::Value = serde_json::from_slice(&decisions[1].1).unwrap();
        assert_eq!(d["iteration"], 2);
        assert_eq!(d["t_decision_ns"], 1010);
        assert_eq!(d["q2_target_mm"], -2.0);
        assert_eq!(d["sad"], 0.5);
        assert!(d["q1_mm"].is_null(), "NaN is null: {d}");
        assert_eq!(d["applied"], "none");
    }

    #[test]
    fn frame_selections_parse_and_keep_what_they_say() {
        assert_eq!(FrameSelection::parse("every"), Ok(FrameSelection::Every));
        assert_eq!(FrameSelection::parse("1"), Ok(FrameSelection::Every));
        assert_eq!(FrameSelection::parse("none"), Ok(FrameSelection::None));
        let third = FrameSelection::parse("3").unwrap();
        let kept: Vec<u64> = (0..7).filter(|&k| third.keeps(k)).collect();
        assert_eq!(kept, [0, 3, 6]);
        assert!(FrameSelection::parse("0").unwrap_err().contains("`0`"));
        assert!(FrameSelection::parse("some").is_err());
    }
}
