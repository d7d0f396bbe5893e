//! The Protocol 2.0 codec against the official ROBOTIS SDK (`dynamixel-sdk`, installed from
//! tools/requirements.txt): the same instructions give byte-identical packets (CRCs included);
//! and the decoder, on random, truncated and corrupted bytes, never panics and never returns a
//! packet that was not sent.

use crate::common;

use std::collections::HashMap;

use hvs::core::dynamixel::protocol::{self, DecodeError};
use hvs::core::dynamixel::xl430::{GOAL_POSITION, PRESENT_POSITION};
use proptest::prelude::*;

/// The SDK's packets by case name (`tools/hvs_tools/dxl_packets.py`).
fn sdk_packets() -> HashMap<String, Vec<u8>> {
    let out = std::process::Command::new("python3")
        .args(["-m", "hvs_tools.dxl_packets"])
        .current_dir(common::repo().join("tools"))
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "the SDK's packets: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|line| {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            let hex = v["hex"].as_str().unwrap();
            let bytes = (0..hex.len())
                .step_by(2)
                .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
                .collect();
            (v["name"].as_str().unwrap().to_string(), bytes)
        })
        .collect()
}

fn built(f: impl FnOnce(&mut [u8]) -> Result<usize, protocol::BufferTooSmall>) -> Vec<u8> {
    let mut buf = [0u8; 128];
    let n = f(&mut buf).unwrap();
    buf[..n].to_vec()
}

#[test]
fn packets_are_byte_identical_to_the_official_sdks() {
    let sdk = sdk_packets();
    let ticks = |v: u32| v.to_le_bytes();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("ping-1", built(|b| protocol::ping(b, 1))),
        (
            "read-3-present-position",
            built(|b| protocol::read(b, 3, PRESENT_POSITION.address, 4)),
        ),
        (
            "write-2-goal-2100",
            built(|b| protocol::write(b, 2, GOAL_POSITION.address, &ticks(2100))),
        ),
        ("reboot-4", built(|b| protocol::reboot(b, 4))),
        (
            "sync-write-goal-1234",
            built(|b| {
                protocol::sync_write(
                    b,
                    GOAL_POSITION.address,
                    &[
                        (1, ticks(2048)),
                        (2, ticks(1995)),
                        (3, ticks(2101)),
                        (4, ticks(2004)),
                    ],
                )
            }),
        ),
        (
            "sync-read-present-position-1234",
            built(|b| protocol::sync_read(b, PRESENT_POSITION.address, 4, &[1, 2, 3, 4])),
        ),
        (
            "write-4-ff-ff-fd-stuffed",
            built(|b| protocol::write(b, 4, GOAL_POSITION.address, &[0xFF, 0xFF, 0xFD, 0x01])),
        ),
    ];
    for (name, ours) in &cases {
        assert_eq!(Some(ours), sdk.get(*name), "{name}");
    }
}

#[test]
fn the_sdks_unstuffed_packet_is_refused_and_ours_decodes_to_its_data() {
    // SDK 4.1.0's txPacket drops the result of its own stuffing when stuffing lengthens the
    // packet, so it sends FF FF FD unstuffed inside the parameters; a decoder following the
    // e-Manual must not take that for a packet.
    let sdk = sdk_packets();
    let as_sent = &sdk["write-4-ff-ff-fd-as-sent"];
    let mut params = [0u8; 16];
    assert_eq!(
        protocol::decode(as_sent, &mut params),
        Err(DecodeError::BadStuffing)
    );
    let ours = built(|b| protocol::write(b, 4, GOAL_POSITION.address, &[0xFF, 0xFF, 0xFD, 0x01]));
    let p = protocol::decode(&ours, &mut params).unwrap();
    assert_eq!(&params[..p.params_len], &[116, 0, 0xFF, 0xFF, 0xFD, 0x01]);
}

/// A status packet of `id` with `params`.
fn status(id: u8, error: u8, params: &[u8]) -> Vec<u8> {
    let mut buf = vec![0u8; 2 * params.len() + 16];
    let n = protocol::status(&mut buf, id, error, params).unwrap();
    buf.truncate(n);
    buf
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_the_decoder(bytes in prop::collection::vec(any::<u8>(), 0..64)) {
        let mut params = [0u8; 32];
        let _ = protocol::decode(&bytes, &mut params);
    }

    #[test]
    fn a_status_packet_round_trips_and_any_truncation_is_incomplete(
        id in 0u8..=252,
        error in any::<u8>(),
        data in prop::collection::vec(any::<u8>(), 0..24),
        cut in 0usize..64,
    ) {
        let packet = status(id, error, &data);
        let mut params = [0u8; 64];
        let p = protocol::decode(&packet, &mut params).unwrap();
        prop_assert_eq!((p.id, p.instruction, p.len), (id, 0x55, packet.len()));
        prop_assert_eq!(params[0], error);
        prop_assert_eq!(&params[1..p.params_len], &data[..]);
        let cut = cut % packet.len();
        let short = protocol::decode(&packet[..cut], &mut params);
        prop_assert!(short.is_err(), "{} of {} bytes decoded", cut, packet.len());
    }

    #[test]
    fn a_corrupted_byte_never_yields_a_position(
        id in 1u8..=252,
        ticks in any::<i32>(),
        at in 0usize..64,
        flip in 1u8..=255,
    ) {
        // A Present Position reply; one byte changed anywhere: the decoder refuses it (CRC-16
        // catches every burst of up to 16 bits), so no wrong position can come out of it.
        let mut packet = status(id, 0, &ticks.to_le_bytes());
        let at = at % packet.len();
        packet[at] ^= flip;
        let mut params = [0u8; 32];
        prop_assert!(protocol::decode(&packet, &mut params).is_err());
    }
}
