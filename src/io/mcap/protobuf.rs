//! Just enough protobuf for Foxglove's `foxglove.RawImage`: the message's encoding and the
//! schema an MCAP channel carries for it (a `google.protobuf.FileDescriptorSet` of
//! `foxglove/RawImage.proto` and the `google/protobuf/timestamp.proto` it imports), written with
//! the wire format's two rules used here: varints and length-delimited fields.

/// Wire types (protobuf encoding guide).
const VARINT: u32 = 0;
const LEN: u32 = 2;
const FIXED32: u32 = 5;

/// `FieldDescriptorProto.Type` values.
const TYPE_INT64: u64 = 3;
const TYPE_INT32: u64 = 5;
const TYPE_FIXED32: u64 = 7;
const TYPE_STRING: u64 = 9;
const TYPE_MESSAGE: u64 = 11;
const TYPE_BYTES: u64 = 12;
/// `FieldDescriptorProto.Label.LABEL_OPTIONAL` (every proto3 singular field).
const LABEL_OPTIONAL: u64 = 1;

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn varint_len(v: u64) -> usize {
    (64 - v.max(1).leading_zeros() as usize).div_ceil(7)
}

fn tag(field: u32, wire: u32, out: &mut Vec<u8>) {
    varint(u64::from(field << 3 | wire), out);
}

fn uint_field(field: u32, v: u64, out: &mut Vec<u8>) {
    tag(field, VARINT, out);
    varint(v, out);
}

fn bytes_field(field: u32, v: &[u8], out: &mut Vec<u8>) {
    tag(field, LEN, out);
    varint(v.len() as u64, out);
    out.extend_from_slice(v);
}

fn fixed32_field(field: u32, v: u32, out: &mut Vec<u8>) {
    tag(field, FIXED32, out);
    out.extend_from_slice(&v.to_le_bytes());
}

/// An RGB8 image as `foxglove.RawImage` (timestamp 1, frame_id 7, width 2, height 3,
/// encoding 4, step 5, data 6), written into `out` (cleared first).
pub fn raw_image_rgb8(
    t_ns: u64,
    frame_id: &str,
    width_px: u32,
    height_px: u32,
    rgb: &[u8],
    out: &mut Vec<u8>,
) {
    out.clear();
    let (seconds, nanos) = (t_ns / 1_000_000_000, t_ns % 1_000_000_000);
    // google.protobuf.Timestamp {seconds 1, nanos 2}: two one-byte tags and their varints.
    tag(1, LEN, out);
    varint((2 + varint_len(seconds) + varint_len(nanos)) as u64, out);
    uint_field(1, seconds, out);
    uint_field(2, nanos, out);
    bytes_field(7, frame_id.as_bytes(), out);
    fixed32_field(2, width_px, out);
    fixed32_field(3, height_px, out);
    bytes_field(4, b"rgb8", out);
    fixed32_field(5, width_px * 3, out);
    bytes_field(6, rgb, out);
}

/// One `FieldDescriptorProto`: name 1, number 3, label 4, type 5, type_name 6, json_name 10.
fn field(name: &str, number: u64, ty: u64, type_name: Option<&str>, json_name: &str) -> Vec<u8> {
    let mut f = Vec::new();
    bytes_field(1, name.as_bytes(), &mut f);
    uint_field(3, number, &mut f);
    uint_field(4, LABEL_OPTIONAL, &mut f);
    uint_field(5, ty, &mut f);
    if let Some(t) = type_name {
        bytes_field(6, t.as_bytes(), &mut f);
    }
    bytes_field(10, json_name.as_bytes(), &mut f);
    f
}

/// One `FileDescriptorProto` of one message: name 1, package 2, dependency 3, message_type 4
/// (a `DescriptorProto`: name 1, field 2), syntax 12.
fn file(name: &str, package: &str, deps: &[&str], message: &str, fields: &[Vec<u8>]) -> Vec<u8> {
    let mut m = Vec::new();
    bytes_field(1, message.as_bytes(), &mut m);
    for f in fields {
        bytes_field(2, f, &mut m);
    }
    let mut out = Vec::new();
    bytes_field(1, name.as_bytes(), &mut out);
    bytes_field(2, package.as_bytes(), &mut out);
    for d in deps {
        bytes_field(3, d.as_bytes(), &mut out);
    }
    bytes_field(4, &m, &mut out);
    bytes_field(12, b"proto3", &mut out);
    out
}

/// The `FileDescriptorSet` (file 1, repeated) of `foxglove.RawImage`, its import first.
pub fn raw_image_descriptor_set() -> Vec<u8> {
    let timestamp = file(
        "google/protobuf/timestamp.proto",
        "google.protobuf",
        &[],
        "Timestamp",
        &[
            field("seconds", 1, TYPE_INT64, None, "seconds"),
            field("nanos", 2, TYPE_INT32, None, "nanos"),
        ],
    );
    let raw_image = file(
        "foxglove/RawImage.proto",
        "foxglove",
        &["google/protobuf/timestamp.proto"],
        "RawImage",
        &[
            field(
                "timestamp",
                1,
                TYPE_MESSAGE,
                Some(".google.protobuf.Timestamp"),
                "timestamp",
            ),
            field("frame_id", 7, TYPE_STRING, None, "frameId"),
            field("width", 2, TYPE_FIXED32, None, "width"),
            field("height", 3, TYPE_FIXED32, None, "height"),
            field("encoding", 4, TYPE_STRING, None, "encoding"),
            field("step", 5, TYPE_FIXED32, None, "step"),
            field("data", 6, TYPE_BYTES, None, "data"),
        ],
    );
    let mut set = Vec::new();
    bytes_field(1, &timestamp, &mut set);
    bytes_field(1, &raw_image, &mut set);
    set
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_are_little_endian_groups_of_seven_bits() {
        let enc = |v| {
            let mut o = Vec::new();
            varint(v, &mut o);
            o
        };
        assert_eq!(enc(1), [1]);
        assert_eq!(enc(300), [0xac, 0x02]);
        assert_eq!(enc(u64::MAX).len(), 10);
        for v in [0, 1, 127, 128, 16_383, 16_384, u64::MAX] {
            assert_eq!(varint_len(v), enc(v).len(), "{v}");
        }
    }

    #[test]
    fn an_image_message_ends_with_its_pixels() {
        let rgb = [7u8; 2 * 3 * 3];
        let mut out = Vec::new();
        raw_image_rgb8(1_500_000_001, "camera", 2, 3, &rgb, &mut out);
        // timestamp {seconds 1, nanos 500000001}: tag 0x0a, its length (2 + 1 + 5 bytes), then
        // seconds' tag and value.
        assert_eq!(&out[..4], &[0x0a, 8, 0x08, 1]);
        assert!(out.ends_with(&[&[0x32, 18][..], &rgb].concat()));
    }
}
