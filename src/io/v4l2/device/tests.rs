//! Tests of the device part that need no camera: opening what is not one, the format
//! checks, bad frames, timestamps and the timeout (on a pipe).

use std::io::Write;
use std::os::fd::AsRawFd;

use v4l::timestamp::Timestamp;

use super::*;

const NONE: &str = "/dev/video-hvs-none";

fn open_err(path: &Path, buffers: u32) -> V4l2Error {
    V4l2Camera::open(path, 640, 480, buffers).unwrap_err()
}

#[test]
fn v4l2_open_missing_device_names_the_path() {
    let err = open_err(Path::new(NONE), 4);
    match &err {
        V4l2Error::Open { device, source } => {
            assert_eq!(device, Path::new(NONE));
            assert_eq!(source.kind(), io::ErrorKind::NotFound);
        }
        other => panic!("expected an Open error, got {other:?}"),
    }
    // The message names the device; the cause is the source, printed by the chain.
    assert_eq!(err.to_string(), format!("{NONE}: cannot open"));
    let chain = format!("{:#}", anyhow::Error::new(err));
    assert!(chain.contains("No such file or directory"), "{chain}");
}

#[test]
fn v4l2_open_non_v4l2_files_fail_querycap() {
    let file = tempfile::NamedTempFile::new().unwrap();
    for path in [Path::new("/dev/null"), file.path()] {
        let err = open_err(path, 4);
        match &err {
            V4l2Error::Io { device, op, source } => {
                assert_eq!(device, path);
                assert_eq!(*op, "VIDIOC_QUERYCAP");
                assert_eq!(source.raw_os_error(), Some(libc::ENOTTY));
            }
            other => panic!("{}: expected an Io error, got {other:?}", path.display()),
        }
        let want = format!("{}: VIDIOC_QUERYCAP failed", path.display());
        assert_eq!(err.to_string(), want);
    }
}

#[test]
fn v4l2_open_rejects_bad_arguments_before_opening() {
    for buffers in [0, 1, 33] {
        let err = open_err(Path::new(NONE), buffers);
        assert!(
            matches!(err, V4l2Error::Invalid { field: "buffers", value, .. } if value == buffers),
            "{err:?}"
        );
    }
    let err = V4l2Camera::open(Path::new(NONE), 0, 480, 4).unwrap_err();
    assert!(matches!(
        err,
        V4l2Error::Invalid {
            field: "want_w",
            ..
        }
    ));
    // A NUL byte in the path is an error, not the crate's panic.
    let path = Path::new(std::ffi::OsStr::from_bytes(b"/dev/vid\0eo0"));
    let err = open_err(path, 4);
    assert!(
        matches!(&err, V4l2Error::Open { source, .. } if source.kind() == io::ErrorKind::InvalidInput),
        "{err:?}"
    );
}

#[test]
fn v4l2_format_choice_prefers_yuyv_unless_mjpeg_is_preferred() {
    let (mjpg, yuyv, rgb3) = (FourCc::MJPG, FourCc::YUYV, FourCc::RGB3);
    assert_eq!(choose_fourcc(&[mjpg, rgb3, yuyv], false), Some(yuyv));
    assert_eq!(choose_fourcc(&[mjpg, rgb3], false), Some(rgb3));
    assert_eq!(choose_fourcc(&[mjpg], false), Some(mjpg));
    assert_eq!(choose_fourcc(&[mjpg, rgb3, yuyv], true), Some(mjpg));
    assert_eq!(choose_fourcc(&[rgb3, yuyv], true), Some(yuyv));
    assert_eq!(choose_fourcc(&[], true), None);
    let err = V4l2Error::NoFormat {
        device: PathBuf::from("/dev/video3"),
        offered: FourCcList(vec![FourCc::new(b"H264")]),
    };
    assert_eq!(
        err.to_string(),
        "/dev/video3: offers pixel formats H264; YUYV, RGB3 or MJPG is needed"
    );
}

/// An MJPEG frame as the driver hands it (a recorded buffer: the encoded frame, the rest of the
/// mapping after `bytesused`) decodes into the image; one cut short is refused, the next good
/// one decodes again.
#[test]
fn v4l2_mjpeg_buffers_decode_and_a_broken_one_is_refused() {
    let (w, h) = (640u32, 480u32);
    let rgb: Vec<u8> = (0..w * h * 3).map(|k| ((k / 3 % w) / 3) as u8).collect();
    let mut jpeg = Vec::new();
    jpeg_encoder::Encoder::new(&mut jpeg, 85)
        .encode(&rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    let mut mapping = jpeg.clone();
    mapping.resize(jpeg.len() + 4096, 0);
    let dev = Path::new("/dev/video3");
    let m = meta(jpeg.len() as u32, Flags::empty());
    let frame = frame_bytes(dev, &mapping, &m, 1).unwrap();
    assert_eq!(frame.len(), jpeg.len());
    let mut decoder = None;
    let mut dst = vec![0u8; 224 * 224 * 3];
    decode_mjpeg(&mut decoder, (w, h), frame, &mut dst, (224, 224)).unwrap();
    // The gradient's middle column of the crop, a third of its way across the full width.
    let middle = dst[(112 * 224 + 112) * 3];
    assert!((100..=113).contains(&middle), "{middle}");
    assert!(decoder.is_some(), "made once, kept");
    let cut = &jpeg[..jpeg.len() / 2];
    assert!(decode_mjpeg(&mut decoder, (w, h), cut, &mut dst, (224, 224)).is_err());
    decode_mjpeg(&mut decoder, (w, h), frame, &mut dst, (224, 224)).unwrap();
    let err = frame_bytes(dev, &mapping, &meta(0, Flags::empty()), 1).unwrap_err();
    assert!(
        matches!(err, V4l2Error::ShortBuffer { got: 0, .. }),
        "{err:?}"
    );
}

fn format(w: u32, h: u32, code: &[u8; 4], stride: u32) -> Format {
    let mut f = Format::new(w, h, FourCC::new(code));
    f.field_order = FieldOrder::Progressive;
    f.stride = stride;
    f
}

#[test]
fn v4l2_negotiated_format_is_checked() {
    let dev = Path::new("/dev/video3");
    let (layout, cam) = layout_of(dev, &format(640, 480, b"YUYV", 0), FourCc::YUYV).unwrap();
    assert_eq!((layout.packing, layout.stride), (Packing::Yuyv, 1280));
    assert_eq!(
        (cam.width, cam.height, cam.bytes_per_line),
        (640, 480, 1280)
    );
    // Padded rows, RGB24 given for YUYV (accepted), odd RGB24 width.
    let (layout, cam) = layout_of(dev, &format(641, 480, b"RGB3", 2000), FourCc::YUYV).unwrap();
    assert_eq!((layout.packing, layout.stride), (Packing::Rgb24, 2000));
    assert_eq!(cam.fourcc, FourCc::RGB3);

    let driver_field = |f: &Format| match layout_of(dev, f, FourCc::YUYV).unwrap_err() {
        V4l2Error::Driver { field, .. } => field,
        other => panic!("expected a Driver error, got {other:?}"),
    };
    assert_eq!(driver_field(&format(641, 480, b"YUYV", 0)), "width");
    assert_eq!(driver_field(&format(0, 480, b"YUYV", 0)), "width");
    assert_eq!(driver_field(&format(640, 40_000, b"YUYV", 0)), "height");
    assert_eq!(
        driver_field(&format(640, 480, b"YUYV", 1000)),
        "bytesperline"
    );
    let mut alternate = format(640, 480, b"YUYV", 0);
    alternate.field_order = FieldOrder::Alternate;
    assert_eq!(driver_field(&alternate), "field");

    let err = layout_of(dev, &format(640, 480, b"MJPG", 0), FourCc::YUYV).unwrap_err();
    assert!(
        matches!(err, V4l2Error::Format { wanted: FourCc::YUYV, got, .. } if got == FourCc::new(b"MJPG")),
        "{err:?}"
    );
}

fn meta(bytesused: u32, flags: Flags) -> Metadata {
    Metadata {
        bytesused,
        flags,
        sequence: 17,
        ..Metadata::default()
    }
}

#[test]
fn v4l2_bad_frames_are_errors_not_panics() {
    let dev = Path::new("/dev/video3");
    let layout = SrcLayout {
        packing: Packing::Yuyv,
        width: 4,
        height: 2,
        stride: 8,
    };
    let buf = [7u8; 20];
    assert_eq!(
        frame_bytes(dev, &buf, &meta(16, Flags::empty()), layout.min_len())
            .unwrap()
            .len(),
        16
    );
    // bytesused beyond the mapping is clamped to it.
    let frame = frame_bytes(dev, &buf, &meta(4096, Flags::empty()), layout.min_len()).unwrap();
    assert_eq!(frame.len(), 20);
    let err = frame_bytes(dev, &buf, &meta(15, Flags::empty()), layout.min_len()).unwrap_err();
    assert!(
        matches!(
            err,
            V4l2Error::ShortBuffer {
                sequence: 17,
                expected: 16,
                got: 15,
                ..
            }
        ),
        "{err:?}"
    );
    let err =
        frame_bytes(dev, &buf[..10], &meta(16, Flags::empty()), layout.min_len()).unwrap_err();
    assert!(
        matches!(err, V4l2Error::ShortBuffer { got: 10, .. }),
        "{err:?}"
    );
    let err = frame_bytes(dev, &buf, &meta(16, Flags::ERROR), layout.min_len()).unwrap_err();
    assert!(
        matches!(err, V4l2Error::CorruptBuffer { sequence: 17, .. }),
        "{err:?}"
    );
}

#[test]
fn v4l2_timestamp_monotonic_or_fallback() {
    let mut m = meta(0, Flags::empty());
    m.timestamp = Timestamp::new(12, 345_678);
    assert_eq!(buffer_time_ns(&m), None, "unflagged timestamp is not used");
    m.flags = Flags::TIMESTAMP_COPY;
    assert_eq!(buffer_time_ns(&m), None, "a copied timestamp is not ours");
    m.flags = Flags::TIMESTAMP_MONOTONIC | Flags::TSTAMP_SRC_SOE | Flags::DONE;
    assert_eq!(buffer_time_ns(&m), Some(12_345_678_000));
    m.timestamp = Timestamp::new(12, 1_000_000);
    assert_eq!(buffer_time_ns(&m), None);
    m.timestamp = Timestamp::new(-1, 0);
    assert_eq!(buffer_time_ns(&m), None);
    m.timestamp = Timestamp::new(0, 0);
    assert_eq!(buffer_time_ns(&m), None);
}

#[test]
fn v4l2_wait_times_out_and_wakes() {
    let dev = Path::new("/dev/video3");
    let (reader, mut writer) = io::pipe().unwrap();
    let fd = reader.as_raw_fd();
    let err = wait_readable(fd, dev, 0).unwrap_err();
    assert!(matches!(err, V4l2Error::Timeout { ms: 0, .. }), "{err:?}");
    let t0 = monotonic_ns();
    let err = wait_readable(fd, dev, 20).unwrap_err();
    assert!(matches!(err, V4l2Error::Timeout { ms: 20, .. }), "{err:?}");
    assert!(monotonic_ns() - t0 >= 20_000_000);
    assert_eq!(err.to_string(), "/dev/video3: no frame within 20 ms");
    writer.write_all(b"x").unwrap();
    wait_readable(fd, dev, -1).unwrap();
    // Readiness without POLLIN (here POLLHUP; a V4L2 queue not streaming gives POLLERR).
    let (reader, writer) = io::pipe().unwrap();
    drop(writer);
    let err = wait_readable(reader.as_raw_fd(), dev, 1000).unwrap_err();
    assert!(
        matches!(err, V4l2Error::PollEvents { revents, .. } if revents & libc::POLLHUP != 0),
        "{err:?}"
    );
}
