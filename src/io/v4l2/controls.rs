//! rt.toml's `[v4l2]` settings as V4L2 controls, in the order they are set: each automatic
//! mode off before the manual value it would override. Pure (the device sets them: `device.rs`).
//! Control ids and the manual exposure mode are linux/v4l2-controls.h's.

use crate::config::V4l2Settings;

const CID_BASE: u32 = 0x0098_0900;
const CID_CAMERA_CLASS_BASE: u32 = 0x009a_0900;
pub const CID_AUTO_WHITE_BALANCE: u32 = CID_BASE + 12;
pub const CID_GAIN: u32 = CID_BASE + 19;
pub const CID_WHITE_BALANCE_TEMPERATURE: u32 = CID_BASE + 26;
pub const CID_EXPOSURE_AUTO: u32 = CID_CAMERA_CLASS_BASE + 1;
pub const CID_EXPOSURE_ABSOLUTE: u32 = CID_CAMERA_CLASS_BASE + 2;
pub const CID_FOCUS_ABSOLUTE: u32 = CID_CAMERA_CLASS_BASE + 10;
pub const CID_FOCUS_AUTO: u32 = CID_CAMERA_CLASS_BASE + 12;
/// V4L2_CID_EXPOSURE_AUTO's menu: V4L2_EXPOSURE_MANUAL.
pub const EXPOSURE_MANUAL: i64 = 1;

/// What a V4L2 camera streamed and had set (`camera.json` of `hvs run`, `camera` in its
/// summary.json): written by capture when it opens the camera.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CameraRecord {
    pub device: String,
    /// The pixel format and size the driver settled on (e.g. `MJPG`, 2048 x 1536).
    pub fourcc: String,
    pub width_px: u32,
    pub height_px: u32,
    pub controls: Vec<ControlRecord>,
}

/// A control set at open: rt.toml's field, the id, the value asked for, the one read back.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ControlRecord {
    pub field: String,
    pub id: u32,
    pub asked: i64,
    pub read_back: Option<i64>,
}

/// One control to set: its id, the rt.toml field it comes from, the value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlannedControl {
    pub id: u32,
    pub field: &'static str,
    pub value: i64,
}

/// The controls `s` asks for, in the order to set them.
pub fn plan(s: &V4l2Settings) -> Vec<PlannedControl> {
    let mut out = Vec::new();
    let mut push = |id, field, value| out.push(PlannedControl { id, field, value });
    if let Some(v) = s.exposure_100us {
        push(
            CID_EXPOSURE_AUTO,
            "exposure_100us (auto exposure off)",
            EXPOSURE_MANUAL,
        );
        push(CID_EXPOSURE_ABSOLUTE, "exposure_100us", v);
    }
    if let Some(v) = s.gain {
        push(CID_GAIN, "gain", v);
    }
    if let Some(v) = s.white_balance_k {
        push(
            CID_AUTO_WHITE_BALANCE,
            "white_balance_k (auto white balance off)",
            0,
        );
        push(CID_WHITE_BALANCE_TEMPERATURE, "white_balance_k", v);
    }
    if let Some(v) = s.focus {
        push(CID_FOCUS_AUTO, "focus (autofocus off)", 0);
        push(CID_FOCUS_ABSOLUTE, "focus", v);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_manual_value_follows_its_automatic_mode_turned_off() {
        assert!(
            plan(&V4l2Settings::default()).is_empty(),
            "nothing asked, nothing set"
        );
        let p = plan(&V4l2Settings {
            exposure_100us: Some(300),
            gain: Some(4),
            white_balance_k: Some(4600),
            focus: None,
            prefer_mjpeg: false,
        });
        let ids: Vec<(u32, i64)> = p.iter().map(|c| (c.id, c.value)).collect();
        assert_eq!(
            ids,
            [
                (0x009a_0901, 1),
                (0x009a_0902, 300),
                (0x0098_0913, 4),
                (0x0098_090c, 0),
                (0x0098_091a, 4600)
            ]
        );
    }

    #[test]
    fn a_camera_record_reads_back_as_written() {
        let record = CameraRecord {
            device: "/dev/video0".into(),
            fourcc: "MJPG".into(),
            width_px: 2048,
            height_px: 1536,
            controls: vec![ControlRecord {
                field: "gain".into(),
                id: CID_GAIN,
                asked: 4,
                read_back: Some(4),
            }],
        };
        let text = serde_json::to_string(&record).unwrap();
        assert_eq!(serde_json::from_str::<CameraRecord>(&text).unwrap(), record);
        assert!(text.contains("\"read_back\":4"), "{text}");
    }
}
