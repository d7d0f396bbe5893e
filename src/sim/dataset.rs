//! The DLBVS training set (paper Sec. 2.2.3, DESIGN.md "DLBVS"): the paper's spiral for the fixed
//! target q* = 0, plus samples around random targets for the target-conditioned network.
//!
//! Every sample is a pure function of (config, seed, index) — configuration, light, occluder,
//! split — so generation is deterministic and can resume anywhere. The files (format
//! `hvs-dataset-v1`, readable with numpy alone) are:
//!
//! - `meta.json`: format, image size, counts, the generating config, `complete` flag.
//! - `samples.csv`: one line per sample, in index order (columns: [`SAMPLE_HEADER`]).
//! - `images.u8`: the current images, `count x height x width x 3` uint8, row-major RGB.
//! - `targets.csv` / `targets.u8`: the target images, same layout; sample column `target_id`.

use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::config::DatasetConfig;
use crate::core::dlbvs::label;
use crate::core::kinematics::TendonMm;
use crate::core::lens::{CameraRecord, LensCamera};
use crate::core::render::{apply_occluders, Light, Occluder, Renderer};
use crate::sim::runs::uniform_disk;

/// Which part of the dataset a sample belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleSet {
    /// The paper's spiral towards the fixed target q* = 0 (target id 0).
    Spiral,
    /// Around a random target.
    Conditioned,
}

/// Everything about one sample, derived from (config, index) alone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleSpec {
    pub index: u64,
    pub set: SampleSet,
    pub heldout: bool,
    pub q_mm: TendonMm,
    pub target_id: u32,
    pub target_q_mm: TendonMm,
    pub light: Light,
    pub occluder: Option<Occluder>,
    pub label: [f64; 2],
}

/// The dataset's sample and target plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub cfg: DatasetConfig,
    pub width_px: u32,
    pub height_px: u32,
    /// Target 0 is q* = 0 (the spiral's); then the random targets.
    pub targets_mm: Vec<TendonMm>,
}

/// Per-sample generator, independent of any other sample.
fn rng_for(seed: u64, stream: u64, index: u64) -> rand_chacha::ChaCha8Rng {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng.set_word_pos(u128::from(index) * 1024);
    rng
}

const STREAM_TARGETS: u64 = 1;
const STREAM_SAMPLES: u64 = 2;
const STREAM_SPLIT: u64 = 3;

impl Plan {
    pub fn new(cfg: DatasetConfig, width_px: u32, height_px: u32) -> Self {
        let mut targets_mm = vec![TendonMm::zeros()];
        for t in 0..cfg.conditioned.targets {
            let mut rng = rng_for(cfg.seed, STREAM_TARGETS, u64::from(t));
            targets_mm.push(uniform_disk(&mut rng, cfg.conditioned.target_radius_mm));
        }
        Self {
            cfg,
            width_px,
            height_px,
            targets_mm,
        }
    }

    pub fn count(&self) -> u64 {
        u64::from(self.cfg.spiral.n)
            + u64::from(self.cfg.conditioned.targets)
                * u64::from(self.cfg.conditioned.samples_per_target)
    }

    /// Sample `index` (0-based): first the spiral, then the conditioned samples target by target.
    pub fn sample(&self, index: u64) -> SampleSpec {
        let cfg = &self.cfg;
        let mut rng = rng_for(cfg.seed, STREAM_SAMPLES, index);
        let n_spiral = u64::from(cfg.spiral.n);
        let (set, q_mm, target_id) = if index < n_spiral {
            // Eq. (9) with x = index + 1 in 1..=n.
            let x = (index + 1) as f64;
            let n = f64::from(cfg.spiral.n);
            let r = cfg.spiral.amplitude_mm / n * x;
            let a = std::f64::consts::TAU * cfg.spiral.periods * x / n;
            (
                SampleSet::Spiral,
                TendonMm::new(r * a.cos(), r * a.sin()),
                0u32,
            )
        } else {
            let k = index - n_spiral;
            let target_id = 1 + (k / u64::from(cfg.conditioned.samples_per_target.max(1))) as u32;
            let target = self.targets_mm[target_id as usize];
            let c = &cfg.conditioned;
            let q = if rng.gen::<f64>() < c.near_fraction {
                target + uniform_disk(&mut rng, c.near_radius_mm)
            } else {
                uniform_disk(&mut rng, c.workspace_radius_mm)
            };
            (SampleSet::Conditioned, q, target_id)
        };
        let a = &cfg.augment;
        let position_mm =
            nalgebra::Vector3::from_fn(|k, _| rng.gen_range(a.light_min_mm[k]..=a.light_max_mm[k]));
        let light = Light {
            position_mm,
            intensity: rng.gen_range(a.intensity_range[0]..=a.intensity_range[1]),
            ambient: rng.gen_range(a.ambient_range[0]..=a.ambient_range[1]),
        };
        let occluder = (rng.gen::<f64>() < a.occlusion_probability).then(|| {
            let w = rng
                .gen_range(a.occluder_size_px[0]..=a.occluder_size_px[1])
                .min(self.width_px);
            let h = rng
                .gen_range(a.occluder_size_px[0]..=a.occluder_size_px[1])
                .min(self.height_px);
            Occluder {
                x_px: rng.gen_range(0..=self.width_px - w),
                y_px: rng.gen_range(0..=self.height_px - h),
                width_px: w,
                height_px: h,
            }
        });
        // Spiral samples are held out one by one; conditioned samples by target, so the
        // held-out targets are never seen in training.
        let heldout = match set {
            SampleSet::Spiral => rng.gen::<f64>() < cfg.heldout_fraction,
            SampleSet::Conditioned => {
                rng_for(cfg.seed, STREAM_SPLIT, u64::from(target_id)).gen::<f64>()
                    < cfg.heldout_fraction
            }
        };
        let target_q_mm = self.targets_mm[target_id as usize];
        SampleSpec {
            index,
            set,
            heldout,
            q_mm,
            target_id,
            target_q_mm,
            light,
            occluder,
            label: label(&q_mm, &target_q_mm, cfg.label_k_per_m),
        }
    }
}

/// Columns of `samples.csv`.
pub const SAMPLE_HEADER: &str = "index,set,split,q1_mm,q2_mm,target_id,target_q1_mm,target_q2_mm,\
label1,label2,light_x_mm,light_y_mm,light_z_mm,light_intensity,ambient,\
occluder_x_px,occluder_y_px,occluder_w_px,occluder_h_px";

fn sample_line(s: &SampleSpec) -> String {
    let o = s.occluder.unwrap_or(Occluder {
        x_px: 0,
        y_px: 0,
        width_px: 0,
        height_px: 0,
    });
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
        s.index,
        match s.set {
            SampleSet::Spiral => "spiral",
            SampleSet::Conditioned => "conditioned",
        },
        if s.heldout { "heldout" } else { "train" },
        s.q_mm.x,
        s.q_mm.y,
        s.target_id,
        s.target_q_mm.x,
        s.target_q_mm.y,
        s.label[0],
        s.label[1],
        s.light.position_mm.x,
        s.light.position_mm.y,
        s.light.position_mm.z,
        s.light.intensity,
        s.light.ambient,
        o.x_px,
        o.y_px,
        o.width_px,
        o.height_px
    )
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: cannot read or write")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not valid JSON")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: was generated with a different configuration; use a new folder")]
    Mismatch { path: PathBuf },
}

fn json_err(path: &Path) -> impl FnOnce(serde_json::Error) -> DatasetError + '_ {
    move |source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `meta.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Meta {
    pub format: String,
    pub width_px: u32,
    pub height_px: u32,
    pub channels: u32,
    pub count: u64,
    pub targets: u64,
    pub complete: bool,
    pub config: DatasetConfig,
    /// The default light of the target images (scene.toml), for the record.
    pub target_light: [f64; 5],
    /// The camera the images were rendered through (absent in datasets made before lenses).
    #[serde(default)]
    pub camera: Option<CameraRecord>,
}

pub const FORMAT: &str = "hvs-dataset-v1";

/// The dataset's `meta.json`: written (incomplete) for a new folder, checked against the plan
/// for a folder being resumed.
fn start_meta(
    dir: &Path,
    plan: &Plan,
    camera: &LensCamera,
    target_light: &Light,
) -> Result<Meta, DatasetError> {
    let meta = Meta {
        format: FORMAT.to_string(),
        width_px: plan.width_px,
        height_px: plan.height_px,
        channels: 3,
        count: plan.count(),
        targets: plan.targets_mm.len() as u64,
        complete: false,
        config: plan.cfg.clone(),
        target_light: [
            target_light.position_mm.x,
            target_light.position_mm.y,
            target_light.position_mm.z,
            target_light.intensity,
            target_light.ambient,
        ],
        camera: Some(CameraRecord::of(camera)),
    };
    let meta_path = dir.join("meta.json");
    if meta_path.exists() {
        let text = std::fs::read_to_string(&meta_path).map_err(io(&meta_path))?;
        let old: Meta = serde_json::from_str(&text).map_err(json_err(&meta_path))?;
        if (Meta {
            complete: false,
            ..old
        }) != meta
        {
            return Err(DatasetError::Mismatch { path: meta_path });
        }
    }
    write_meta(&meta_path, &meta)?;
    Ok(meta)
}

/// The target images and `targets.csv` (few: always rewritten in full).
fn write_targets(
    dir: &Path,
    plan: &Plan,
    renderer: &mut Renderer,
    robot: &crate::core::kinematics::Tdcr,
    target_light: &Light,
    frame: &mut [u8],
) -> Result<(), DatasetError> {
    let targets_bin = dir.join("targets.u8");
    let mut tb = BufWriter::new(std::fs::File::create(&targets_bin).map_err(io(&targets_bin))?);
    let mut tcsv = String::from("target_id,q1_mm,q2_mm\n");
    for (id, q) in plan.targets_mm.iter().enumerate() {
        renderer.render(&robot.camera_pose(q), target_light, frame);
        tb.write_all(frame).map_err(io(&targets_bin))?;
        tcsv.push_str(&format!("{id},{},{}\n", q.x, q.y));
    }
    tb.flush().map_err(io(&targets_bin))?;
    let targets_csv = dir.join("targets.csv");
    std::fs::write(&targets_csv, tcsv).map_err(io(&targets_csv))
}

/// The sample files opened for appending after their complete prefix (present in both): the
/// image file cut to it, `samples.csv` rewritten up to it. Returns the writers and where to go on.
fn resume(
    dir: &Path,
    plan: &Plan,
    frame_len: u64,
) -> Result<(BufWriter<std::fs::File>, std::fs::File, u64), DatasetError> {
    let images = dir.join("images.u8");
    let samples = dir.join("samples.csv");
    let have_images = std::fs::metadata(&images)
        .map(|m| m.len() / frame_len)
        .unwrap_or(0);
    let have_lines = std::fs::read_to_string(&samples)
        .map(|t| {
            t.lines()
                .skip(1)
                .filter(|l| l.ends_with(|c: char| c.is_ascii_digit()))
                .count() as u64
        })
        .unwrap_or(0);
    let start = have_images.min(have_lines).min(plan.count());
    let mut img = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&images)
        .map_err(io(&images))?;
    img.set_len(start * frame_len).map_err(io(&images))?;
    img.seek(std::io::SeekFrom::End(0)).map_err(io(&images))?;
    let mut csv_text = String::from(SAMPLE_HEADER);
    csv_text.push('\n');
    for i in 0..start {
        csv_text.push_str(&sample_line(&plan.sample(i)));
    }
    std::fs::write(&samples, &csv_text).map_err(io(&samples))?;
    let csv = std::fs::OpenOptions::new()
        .append(true)
        .open(&samples)
        .map_err(io(&samples))?;
    Ok((BufWriter::new(img), csv, start))
}

/// Writes (or resumes) a dataset in `dir`; `progress(done, total)` after each sample. Target
/// images use `target_light` and no occluder. Returns the number of samples rendered now.
pub fn generate(
    dir: &Path,
    plan: &Plan,
    renderer: &mut Renderer,
    robot: &crate::core::kinematics::Tdcr,
    target_light: &Light,
    mut progress: impl FnMut(u64, u64),
) -> Result<u64, DatasetError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let frame_len = renderer.frame_len() as u64;
    let mut meta = start_meta(dir, plan, renderer.camera(), target_light)?;
    let mut frame = vec![0u8; frame_len as usize];
    write_targets(dir, plan, renderer, robot, target_light, &mut frame)?;
    let (mut img, mut csv, start) = resume(dir, plan, frame_len)?;
    let (images, samples) = (dir.join("images.u8"), dir.join("samples.csv"));
    let total = plan.count();
    for i in start..total {
        let s = plan.sample(i);
        renderer.render(&robot.camera_pose(&s.q_mm), &s.light, &mut frame);
        if let Some(o) = &s.occluder {
            apply_occluders(renderer.camera(), &mut frame, std::slice::from_ref(o));
        }
        img.write_all(&frame).map_err(io(&images))?;
        // The image is on disk before its CSV line, so every line has its image on resume.
        img.flush().map_err(io(&images))?;
        csv.write_all(sample_line(&s).as_bytes())
            .map_err(io(&samples))?;
        progress(i + 1, total);
    }
    meta.complete = true;
    write_meta(&dir.join("meta.json"), &meta)?;
    Ok(total - start)
}

fn write_meta(path: &Path, meta: &Meta) -> Result<(), DatasetError> {
    let text = serde_json::to_string_pretty(meta).map_err(json_err(path))?;
    std::fs::write(path, text + "\n").map_err(io(path))
}
