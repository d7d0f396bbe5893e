//! `hvs bench capture`: an MJPEG camera frame to the controller's image
//! (`hvs::io::v4l2::MjpegDecoder`): decoded at JPEG's DCT-domain scale, then cropped and
//! resampled, against the same frame decoded at full size and resampled, in the same run. The
//! frame is a lab's own (`--jpeg FILE`) or a chessboard view rendered through the 110° lens at
//! its 2048 x 1536 sensor, with sensor noise, encoded at `--quality`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use hvs::io::report::percentile;
use hvs::io::v4l2::MjpegDecoder;
use rand::SeedableRng;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// An MJPEG frame of the lab's camera (a JPEG file); default: a rendered 2048 x 1536 view.
    #[arg(long)]
    jpeg: Option<PathBuf>,
    /// JPEG quality of the rendered frame.
    #[arg(long, default_value_t = 85)]
    quality: u8,
    /// The calibration the rendered view is taken through (its sensor size is the frame's).
    #[arg(long, default_value = "rt-config/lenses/wide-110-plumb-bob.yaml")]
    calibration: PathBuf,
    /// The configuration whose camera.toml gives the controller's image size.
    #[arg(long, default_value = "rt-config")]
    config: PathBuf,
    #[arg(long, default_value_t = 500)]
    runs: usize,
}

/// Sensor noise of the rendered view (DN): a camera's frames are never clean, and noise is
/// what JPEG spends its bits on.
const RENDER_NOISE_DN: f64 = 2.0;

pub fn run(args: Args) -> Result<()> {
    if args.runs == 0 {
        bail!("--runs 0: at least one run");
    }
    let cfg = hvs::config::Config::load_dir(&args.config)?;
    let image = cfg.camera.lens();
    let dst = (image.width_px, image.height_px);
    let (jpeg, src, what) = match &args.jpeg {
        Some(file) => {
            let bytes =
                std::fs::read(file).with_context(|| format!("{}: cannot read", file.display()))?;
            let header = turbojpeg::read_header(&bytes)
                .with_context(|| format!("{}: not a JPEG", file.display()))?;
            let side = |v: usize| u32::try_from(v).context("a side over 4 billion px");
            let src = (side(header.width)?, side(header.height)?);
            (bytes, src, file.display().to_string())
        }
        None => rendered_frame(&args)?,
    };
    let mut scaled = vec![0u8; dst.0 as usize * dst.1 as usize * 3];
    let mut full = scaled.clone();
    let mut scaled_decoder = MjpegDecoder::new(src, dst, false)?;
    let mut full_decoder = MjpegDecoder::new(src, dst, true)?;
    let at = scaled_decoder.decoded_size();
    scaled_decoder.decode_into(&jpeg, &mut scaled)?;
    full_decoder.decode_into(&jpeg, &mut full)?;
    let diff: Vec<u32> = (scaled.iter().zip(&full))
        .map(|(a, b)| u32::from(a.abs_diff(*b)))
        .collect();
    let mean = diff.iter().sum::<u32>() as f64 / diff.len() as f64;
    println!(
        "{what}: {} x {} px, {} bytes -> {} x {} px (decoded at {} x {})",
        src.0,
        src.1,
        jpeg.len(),
        dst.0,
        dst.1,
        at.0,
        at.1
    );
    let (t_scaled, t_full) = super::interleaved_us(
        args.runs,
        || {
            let r = scaled_decoder.decode_into(std::hint::black_box(&jpeg), &mut scaled);
            assert!(r.is_ok(), "the frame decoded once");
        },
        || {
            let r = full_decoder.decode_into(std::hint::black_box(&jpeg), &mut full);
            assert!(r.is_ok(), "the frame decoded once");
        },
    );
    let (s50, s99) = (percentile(&t_scaled, 50.0), percentile(&t_scaled, 99.0));
    let (f50, f99) = (percentile(&t_full, 50.0), percentile(&t_full, 99.0));
    println!(
        "{} runs interleaved: DCT-scaled decode + resample p50 {:.2} ms, p99 {:.2} ms; full-size decode + resample p50 {:.2} ms, p99 {:.2} ms ({:.2}x at p50)",
        args.runs,
        s50 * 1e-3,
        s99 * 1e-3,
        f50 * 1e-3,
        f99 * 1e-3,
        s50 / f50
    );
    println!(
        "the two images differ by {mean:.2} levels on average, {} at most",
        diff.iter().max().copied().unwrap_or(0)
    );
    Ok(())
}

/// A chessboard view through `--calibration` at its sensor size, with sensor noise, as RGB
/// JPEG at `--quality`: the frame, its size and what it is.
fn rendered_frame(args: &Args) -> Result<(Vec<u8>, (u32, u32), String)> {
    use hvs::core::render::chessboard::{self, Chessboard, ViewSpread};
    let camera = hvs::io::calibration::load(&args.calibration)?;
    let board = Chessboard {
        cols: 9,
        rows: 6,
        square_mm: 25.0,
    };
    let spread = ViewSpread {
        board_fraction: [0.5, 0.7],
        max_tilt_deg: 20.0,
        max_turn_deg: 10.0,
        margin_fraction: 0.03,
    };
    let pose = chessboard::view_poses(&board, &camera, &spread, 1, 1)
        .and_then(|p| p.into_iter().next())
        .context("no view of the board fits the sensor")?;
    let mut gray = vec![0u8; camera.pixel_count()];
    chessboard::render(&board, &camera, &pose, &mut gray);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    hvs::core::render::add_sensor_noise(&mut gray, RENDER_NOISE_DN, &mut rng);
    let rgb: Vec<u8> = gray.iter().flat_map(|&g| [g, g, g]).collect();
    let (w, h) = (camera.width_px, camera.height_px);
    let mut jpeg = Vec::new();
    let side = |v: u32| u16::try_from(v).context("a sensor side over 65535 px");
    jpeg_encoder::Encoder::new(&mut jpeg, args.quality)
        .encode(&rgb, side(w)?, side(h)?, jpeg_encoder::ColorType::Rgb)
        .context("encoding the rendered frame")?;
    let what = format!(
        "a chessboard view through {} (noise {RENDER_NOISE_DN} DN, quality {})",
        args.calibration.display(),
        args.quality
    );
    Ok((jpeg, (w, h), what))
}
