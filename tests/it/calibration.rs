//! Calibration files (`io::calibration`): a ROS `camera_info` and an OpenCV FileStorage file of
//! the same camera load to the same lens; each kind of bad file is refused naming the file and
//! the field; what hvs writes reads back to the same lens.

use std::path::PathBuf;

use hvs::core::lens::Distortion;
use hvs::io::calibration::{self, CalibrationError};

/// The paper's OV3660 behind a 110-degree lens, as ROS's `camera_calibration` writes it.
const ROS: &str = "image_width: 2048
image_height: 1536
camera_name: ov3660
camera_matrix:
  rows: 3
  cols: 3
  data: [720.5, 0, 1023.25, 0, 722.0, 767.75, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.3, 0.09, 0.001, -0.0005, -0.012]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [720.5, 0, 1023.25, 0, 0, 722.0, 767.75, 0, 0, 0, 1, 0]
";

/// The same camera as OpenCV's calibration sample writes it (`cv::FileStorage`).
const OPENCV: &str = "%YAML:1.0
---
calibration_time: \"Fri Dec 25 07:00:00 2026\"
image_width: 2048
image_height: 1536
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 7.2050000000000000e+02, 0., 1.0232500000000000e+03, 0.,
       7.2200000000000000e+02, 7.6775000000000000e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -3.0000000000000000e-01, 9.0000000000000000e-02,
       1.0000000000000000e-03, -5.0000000000000000e-04,
       -1.2000000000000000e-02 ]
avg_reprojection_error: 1.9600000000000000e-01
";

fn write(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("hvs-calibration-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_ros_and_an_opencv_file_of_the_same_camera_load_to_the_same_lens() {
    let ros = calibration::load(&write("ros.yaml", ROS)).unwrap();
    let opencv = calibration::load(&write("opencv.yml", OPENCV)).unwrap();
    assert_eq!(ros, opencv);
    assert_eq!((ros.width_px, ros.height_px), (2048, 1536));
    // hvs's pixel convention: the principal point 0.5 px from OpenCV's.
    assert_eq!(ros.intrinsics.cx_px, 1023.75);
    assert_eq!(ros.intrinsics.to_opencv(), [720.5, 722.0, 1023.25, 767.75]);
    assert_eq!(
        ros.distortion,
        Distortion::PlumbBob([-0.3, 0.09, 0.001, -0.0005, -0.012])
    );
    // What hvs writes reads back to the same lens, both models.
    let back = calibration::parse(&calibration::to_ros_yaml(&ros, "ov3660")).unwrap();
    assert_eq!(back, ros);
    let fisheye = hvs::core::lens::LensCamera {
        distortion: Distortion::Equidistant([0.02, -0.01, 0.004, -0.001]),
        ..ros
    };
    let back = calibration::parse(&calibration::to_ros_yaml(&fisheye, "fish")).unwrap();
    assert_eq!(back, fisheye);
}

#[test]
fn each_kind_of_bad_file_is_refused_naming_the_file_and_the_field() {
    let cases: [(&str, &str, &str, &str); 9] = [
        (
            "unknown model",
            "distortion_model: plumb_bob",
            "distortion_model: rational_polynomial",
            "distortion_model",
        ),
        (
            "wrong count",
            "cols: 5\n  data: [-0.3, 0.09, 0.001, -0.0005, -0.012]",
            "cols: 4\n  data: [-0.3, 0.09, 0.001, -0.0005]",
            "distortion_coefficients.data",
        ),
        (
            "count against rows x cols",
            "cols: 5\n  data: [-0.3,",
            "cols: 6\n  data: [-0.3,",
            "distortion_coefficients.data",
        ),
        (
            "non-finite",
            "data: [720.5, 0, 1023.25",
            "data: [.nan, 0, 1023.25",
            "camera_matrix.data",
        ),
        (
            "singular",
            "data: [720.5, 0, 1023.25, 0, 722.0",
            "data: [720.5, 0, 1023.25, 0, 0.0",
            "camera_matrix.data",
        ),
        (
            "skew",
            "data: [720.5, 0, 1023.25",
            "data: [720.5, 0.3, 1023.25",
            "camera_matrix.data",
        ),
        (
            "not 3 x 3",
            "rows: 3\n  cols: 3\n  data: [720.5",
            "rows: 2\n  cols: 3\n  data: [720.5",
            "camera_matrix",
        ),
        ("no size", "image_width: 2048\n", "", "image_width"),
        (
            "zero size",
            "image_height: 1536",
            "image_height: 0",
            "image_height",
        ),
    ];
    for (what, from, to, field) in cases {
        assert!(ROS.contains(from), "{what}: the case does not apply");
        let path = write(
            &format!("bad-{}.yaml", what.replace(' ', "-")),
            &ROS.replacen(from, to, 1),
        );
        let err = calibration::load(&path).unwrap_err();
        let msg = err.to_string();
        assert!(
            matches!(&err, CalibrationError::Field { field: f, .. } if f == field),
            "{what}: {msg}"
        );
        assert!(msg.contains(&path.display().to_string()), "{what}: {msg}");
    }
    // OpenCV's 4 coefficients without a model name are ambiguous (k1 k2 p1 p2, or fisheye).
    let four = OPENCV.replacen("rows: 5", "rows: 4", 1).replacen(
        ",\n       -1.2000000000000000e-02 ]",
        " ]",
        1,
    );
    let err = calibration::parse(&four).unwrap_err();
    assert!(
        matches!(&err, calibration::Parse::Field(f, _) if f == "distortion_model"),
        "{err:?}"
    );
    // Not YAML, and not there.
    assert!(matches!(
        calibration::load(&write("garbage.yaml", "camera_matrix: [unclosed")),
        Err(CalibrationError::Yaml { .. })
    ));
    assert!(matches!(
        calibration::load(&PathBuf::from("/nonexistent/cal.yaml")),
        Err(CalibrationError::Read { .. })
    ));
}

/// camera.toml in `dir` naming the calibration `ros.yaml` beside it, with `extra` lines.
fn camera_toml(dir: &std::path::Path, extra: &str) -> PathBuf {
    std::fs::write(dir.join("ros.yaml"), ROS).unwrap();
    let path = dir.join("camera.toml");
    let text = format!("width_px = 224\nheight_px = 224\ncalibration = \"ros.yaml\"\n{extra}");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn camera_toml_names_a_calibration_whose_size_is_the_sensors() {
    use hvs::config::{CameraConfig, ConfigError};
    let dir = crate::common::tmpdir("camera-calibration");
    // The working image is the calibrated sensor's centre crop resampled (the capture's).
    let cfg = CameraConfig::load(&camera_toml(&dir, "sensor_px = [2048, 1536]\n")).unwrap();
    let sensor = calibration::load(&dir.join("ros.yaml")).unwrap();
    assert_eq!(cfg.lens(), sensor.working_image(224, 224));
    assert!((cfg.lens().intrinsics.fx_px - 720.5 * 224.0 / 1536.0).abs() < 1e-12);
    // A calibration of another size than the sensor's is refused naming the file and field.
    let err = CameraConfig::load(&camera_toml(&dir, "sensor_px = [1920, 1080]\n")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, ConfigError::Range { .. }), "{msg}");
    for part in ["ros.yaml", "image_width", "2048", "1920", "sensor_px"] {
        assert!(msg.contains(part), "{msg:?} does not name {part:?}");
    }
    // Without the sensor's size, or with a pinhole's field of view too, camera.toml is refused.
    let err = CameraConfig::load(&camera_toml(&dir, "")).unwrap_err();
    assert!(err.to_string().contains("sensor_px"), "{err}");
    let both = "sensor_px = [2048, 1536]\nhfov_deg = 110.0\n";
    let err = CameraConfig::load(&camera_toml(&dir, both)).unwrap_err();
    assert!(err.to_string().contains("hfov_deg"), "{err}");
    // A bad calibration file: camera.toml's field, then the file's own field as the cause.
    let path = camera_toml(&dir, "sensor_px = [2048, 1536]\n");
    std::fs::write(
        dir.join("ros.yaml"),
        ROS.replace("plumb_bob", "rational_polynomial"),
    )
    .unwrap();
    let err = CameraConfig::load(&path).unwrap_err();
    assert!(err.to_string().contains("camera.toml") && err.to_string().contains("calibration"));
    let cause = std::error::Error::source(&err)
        .expect("the calibration's error")
        .to_string();
    assert!(
        cause.contains("ros.yaml") && cause.contains("distortion_model"),
        "{cause}"
    );
}
