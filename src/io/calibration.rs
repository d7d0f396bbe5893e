//! Camera calibration files: ROS `camera_info` YAML and OpenCV FileStorage YAML, read into a
//! [`LensCamera`].
//!
//! ROS (`camera_calibration_parsers`' format): `image_width`, `image_height`, `camera_matrix`
//! and `distortion_coefficients` as `{rows, cols, data}`, `distortion_model` (`plumb_bob`: 5
//! coefficients, `equidistant`: 4). OpenCV (`cv::FileStorage`, as its calibration sample writes
//! it): the first line `%YAML:1.0`, the same keys, matrices tagged `!!opencv-matrix` with a `dt`;
//! `distortion_model` is optional there (5 coefficients: `plumb_bob`; 4: say which, as OpenCV's
//! own 4-coefficient and fisheye results look alike). Both write `cx, cy` with the top-left
//! pixel's centre at (0, 0): hvs's are 0.5 more (`core::lens`). A bad file is refused naming the
//! file and the field.

use std::path::{Path, PathBuf};

use yaml_rust2::{Yaml, YamlLoader};

use crate::core::lens::{Distortion, Intrinsics, LensCamera};

/// Why a calibration file was refused.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("{path}: cannot read")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not YAML")]
    Yaml {
        path: PathBuf,
        #[source]
        source: yaml_rust2::ScanError,
    },
    #[error("{path}: field `{field}`: {problem}")]
    Field {
        path: PathBuf,
        field: String,
        problem: String,
    },
}

/// Reads a ROS `camera_info` or OpenCV FileStorage YAML file.
pub fn load(path: &Path) -> Result<LensCamera, CalibrationError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Read {
        path: path.to_owned(),
        source,
    })?;
    parse(&text).map_err(|e| match e {
        Parse::Yaml(source) => CalibrationError::Yaml {
            path: path.to_owned(),
            source,
        },
        Parse::Field(field, problem) => CalibrationError::Field {
            path: path.to_owned(),
            field,
            problem,
        },
    })
}

/// A parse failure before the file's name is known.
#[derive(Debug)]
pub enum Parse {
    Yaml(yaml_rust2::ScanError),
    Field(String, String),
}

fn bad(field: &str, problem: impl Into<String>) -> Parse {
    Parse::Field(field.to_string(), problem.into())
}

/// Parses the text of a calibration file (either kind).
pub fn parse(text: &str) -> Result<LensCamera, Parse> {
    // OpenCV's `%YAML:1.0` is not a YAML directive: the YAML reader would refuse it.
    let opencv = text.trim_start().starts_with("%YAML:");
    let body = if opencv {
        text.trim_start()
            .split_once('\n')
            .map_or("", |(_, rest)| rest)
    } else {
        text
    };
    let docs = YamlLoader::load_from_str(body).map_err(Parse::Yaml)?;
    let doc = docs
        .first()
        .ok_or_else(|| bad("(document)", "the file is empty"))?;
    let width_px = size(doc, "image_width")?;
    let height_px = size(doc, "image_height")?;
    let k = matrix(doc, "camera_matrix", 3, 3)?;
    let intrinsics = intrinsics(&k)?;
    let coefficients = coefficients(doc)?;
    let model = match &doc["distortion_model"] {
        Yaml::BadValue if opencv => None,
        Yaml::String(s) => Some(s.as_str()),
        other => {
            return Err(bad(
                "distortion_model",
                format!("{other:?} is not a model name"),
            ))
        }
    };
    let distortion = distortion(model, &coefficients)?;
    Ok(LensCamera {
        width_px,
        height_px,
        intrinsics,
        distortion,
    })
}

fn size(doc: &Yaml, field: &str) -> Result<u32, Parse> {
    match doc[field].as_i64() {
        Some(v) if (1..=100_000).contains(&v) => Ok(v as u32),
        Some(v) => Err(bad(field, format!("{v} px is not an image size"))),
        None => Err(bad(field, "missing, or not an integer")),
    }
}

/// A number of the file (YAML reads `720` as an integer and `720.0` as a real).
fn number(v: &Yaml) -> Option<f64> {
    match v {
        Yaml::Integer(i) => Some(*i as f64),
        Yaml::Real(_) => v.as_f64(),
        _ => None,
    }
}

/// A `{rows, cols, data}` matrix of `rows x cols` finite numbers, row-major.
fn matrix(doc: &Yaml, field: &str, rows: i64, cols: i64) -> Result<Vec<f64>, Parse> {
    let m = &doc[field];
    if m.is_badvalue() {
        return Err(bad(field, "missing"));
    }
    let (r, c) = (m["rows"].as_i64(), m["cols"].as_i64());
    if (r, c) != (Some(rows), Some(cols)) {
        return Err(bad(
            field,
            format!("rows x cols {r:?} x {c:?}, expected {rows} x {cols}"),
        ));
    }
    data(m, field, (rows * cols) as usize)
}

/// The `data` of a matrix: `n` finite numbers.
fn data(m: &Yaml, field: &str, n: usize) -> Result<Vec<f64>, Parse> {
    let key = format!("{field}.data");
    let items = m["data"]
        .as_vec()
        .ok_or_else(|| bad(&key, "missing, or not a list"))?;
    if items.len() != n {
        return Err(bad(&key, format!("{} numbers, expected {n}", items.len())));
    }
    items
        .iter()
        .enumerate()
        .map(|(i, v)| match number(v) {
            Some(x) if x.is_finite() => Ok(x),
            _ => Err(bad(
                &key,
                format!("item {i} = {v:?} is not a finite number"),
            )),
        })
        .collect()
}

/// The distortion coefficients: one row (or column) of any length.
fn coefficients(doc: &Yaml) -> Result<Vec<f64>, Parse> {
    const FIELD: &str = "distortion_coefficients";
    let m = &doc[FIELD];
    if m.is_badvalue() {
        return Err(bad(FIELD, "missing"));
    }
    let (r, c) = (
        m["rows"].as_i64().unwrap_or(-1),
        m["cols"].as_i64().unwrap_or(-1),
    );
    if !(r == 1 || c == 1) || r < 0 || c < 0 {
        return Err(bad(
            FIELD,
            format!("rows x cols {r} x {c}: not one row or column"),
        ));
    }
    data(m, FIELD, (r * c) as usize)
}

/// `fx, fy, cx, cy` of `[fx 0 cx; 0 fy cy; 0 0 1]`: no skew, positive focal lengths.
fn intrinsics(k: &[f64]) -> Result<Intrinsics, Parse> {
    const FIELD: &str = "camera_matrix.data";
    if k[0] <= 0.0 || k[4] <= 0.0 {
        return Err(bad(
            FIELD,
            format!(
                "fx = {}, fy = {}: singular (focal lengths must be > 0)",
                k[0], k[4]
            ),
        ));
    }
    let zeros = [(1, "skew"), (3, "[1][0]"), (6, "[2][0]"), (7, "[2][1]")];
    if let Some((_, name)) = zeros.iter().find(|(i, _)| k[*i] != 0.0) {
        return Err(bad(
            FIELD,
            format!("{name} is not 0: not a pinhole matrix hvs models"),
        ));
    }
    if k[8] != 1.0 {
        return Err(bad(FIELD, format!("[2][2] = {}, expected 1", k[8])));
    }
    Ok(Intrinsics::from_opencv(k[0], k[4], k[2], k[5]))
}

fn distortion(model: Option<&str>, d: &[f64]) -> Result<Distortion, Parse> {
    const FIELD: &str = "distortion_coefficients.data";
    let count = |n: usize, name: &str| {
        if d.len() == n {
            Ok(())
        } else {
            Err(bad(
                FIELD,
                format!("{} coefficients, {name} has {n}", d.len()),
            ))
        }
    };
    match model {
        Some("plumb_bob") => {
            count(5, "plumb_bob")?;
            Ok(Distortion::PlumbBob([d[0], d[1], d[2], d[3], d[4]]))
        }
        Some("equidistant") | Some("fisheye") => {
            count(4, "equidistant")?;
            Ok(Distortion::Equidistant([d[0], d[1], d[2], d[3]]))
        }
        Some(other) => Err(bad(
            "distortion_model",
            format!("`{other}` is not plumb_bob or equidistant"),
        )),
        // OpenCV without a model name: 5 coefficients are OpenCV's default model.
        None if d.len() == 5 => distortion(Some("plumb_bob"), d),
        None => Err(bad(
            "distortion_model",
            format!(
                "missing with {} coefficients: name plumb_bob (5) or equidistant (4)",
                d.len()
            ),
        )),
    }
}

/// The ROS `camera_info` YAML of `cam` (what `camera_calibration` writes; `camera_name` given).
pub fn to_ros_yaml(cam: &LensCamera, camera_name: &str) -> String {
    let [fx, fy, cx, cy] = cam.intrinsics.to_opencv();
    let (model, coefficients): (&str, Vec<f64>) = match cam.distortion {
        Distortion::None => ("plumb_bob", vec![0.0; 5]),
        Distortion::PlumbBob(k) => ("plumb_bob", k.to_vec()),
        Distortion::Equidistant(k) => ("equidistant", k.to_vec()),
    };
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0];
    let p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {camera_name}\n\
         camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]\n\
         distortion_model: {model}\n\
         distortion_coefficients:\n  rows: 1\n  cols: {}\n  data: [{}]\n\
         rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\n\
         projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}]\n",
        cam.width_px,
        cam.height_px,
        list(&k),
        coefficients.len(),
        list(&coefficients),
        list(&p),
    )
}
