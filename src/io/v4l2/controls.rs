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
}
