//! `hvs camera calibrate --v4l2 DEV --views N`: chessboard views grabbed live, one per prompt
//! (Enter takes a view, `q` stops), written as PNG into `--images` for the calibration that
//! follows. The prompt loop runs on any [`ViewSource`]; the V4L2 camera is the live one.

use std::io::{BufRead, Write};
use std::path::Path;

use anyhow::{bail, Context, Result};

/// Longest wait for the frame after a prompt (ms): a 2048 x 1536 stream at a few frames a
/// second delivers well within it.
#[cfg(feature = "v4l2")]
const GRAB_TIMEOUT_MS: i32 = 3000;

/// Where the views come from.
pub trait ViewSource {
    /// The views' size (px).
    fn size_px(&self) -> (u32, u32);
    /// One view, RGB8 of [`Self::size_px`], exposed after the call began as far as the source
    /// can tell.
    fn grab(&mut self, rgb: &mut [u8]) -> Result<()>;
}

/// What a line typed at the prompt asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Answer {
    Take,
    Stop,
}

fn answer(line: &str) -> Option<Answer> {
    match line.trim() {
        "" => Some(Answer::Take),
        "q" | "Q" => Some(Answer::Stop),
        _ => None,
    }
}

/// Prompts for up to `views` views on `prompt`, reading the answers from `input`, and writes
/// each taken view to `dir/view-NN.png`. `dir` must be new or empty, so that no view of an
/// earlier session is calibrated with these. Ends early on `q` or the end of `input`; returns
/// how many views were written.
pub fn grab_views(
    source: &mut impl ViewSource,
    views: usize,
    dir: &Path,
    input: &mut impl BufRead,
    prompt: &mut impl Write,
) -> Result<usize> {
    prepare_dir(dir)?;
    let (w, h) = source.size_px();
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    let mut taken = 0;
    while taken < views {
        write!(
            prompt,
            "view {}/{views}: hold the board still where no view had it yet, then Enter (q Enter: stop) ",
            taken + 1
        )?;
        prompt.flush()?;
        let mut line = String::new();
        if input
            .read_line(&mut line)
            .context("reading the prompt's answer")?
            == 0
        {
            writeln!(prompt)?;
            break;
        }
        match answer(&line) {
            Some(Answer::Take) => {
                source.grab(&mut rgb)?;
                let file = dir.join(format!("view-{taken:02}.png"));
                hvs::io::png::save_rgb_png(&file, w, h, &rgb)
                    .with_context(|| format!("writing {}", file.display()))?;
                writeln!(prompt, "  wrote {}", file.display())?;
                taken += 1;
            }
            Some(Answer::Stop) => break,
            None => writeln!(
                prompt,
                "  `{}`: Enter takes the view, q and Enter stops",
                line.trim()
            )?,
        }
    }
    Ok(taken)
}

/// Creates `dir`, or checks that it holds nothing.
fn prepare_dir(dir: &Path) -> Result<()> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir)
            .with_context(|| format!("--images {}: reading the folder", dir.display()))?;
        if let Some(entry) = entries.next() {
            let name = entry?.file_name();
            bail!(
                "--images {}: holds {} already; grabbed views go to a new or empty folder, so that no earlier view is calibrated with them",
                dir.display(),
                name.to_string_lossy()
            );
        }
        return Ok(());
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
}

/// `WxH` in pixels, each side in 2..=32768.
pub fn parse_size_px(s: &str) -> Result<(u32, u32), String> {
    super::parse_by(s, 2..=1 << 15, "WIDTHxHEIGHT, e.g. 2048x1536", "side (px)")
}

/// A V4L2 camera streaming at the calibration's size.
#[cfg(feature = "v4l2")]
pub struct V4l2Views {
    camera: hvs::io::v4l2::V4l2Camera,
    size_px: (u32, u32),
}

#[cfg(feature = "v4l2")]
impl V4l2Views {
    /// Opens `device` at `size_px`, refused if the driver streams another size: a calibration
    /// is of the size the camera will stream (camera.toml's `sensor_px`).
    pub fn open(device: &Path, size_px: (u32, u32)) -> Result<Self> {
        let (w, h) = size_px;
        let camera = hvs::io::v4l2::V4l2Camera::open(device, w, h, 4)?;
        let got = camera.format();
        if (got.width, got.height) != size_px {
            bail!(
                "{}: the driver streams {}x{} {}, not the --size {w}x{h} asked for",
                device.display(),
                got.width,
                got.height,
                got.fourcc
            );
        }
        Ok(Self { camera, size_px })
    }
}

#[cfg(feature = "v4l2")]
impl ViewSource for V4l2Views {
    fn size_px(&self) -> (u32, u32) {
        self.size_px
    }

    /// Drops the frames the driver queued while the prompt waited, then takes the next good
    /// one (a frame the driver flags as bad is skipped, as in the capture process).
    fn grab(&mut self, rgb: &mut [u8]) -> Result<()> {
        use hvs::io::v4l2::V4l2Error;
        let (w, h) = self.size_px;
        let ring = self.camera.buffer_count();
        for _ in 0..=ring {
            match self.camera.capture_into(rgb, w, h, 0) {
                Ok(_)
                | Err(
                    V4l2Error::CorruptBuffer { .. }
                    | V4l2Error::ShortBuffer { .. }
                    | V4l2Error::BadMjpeg { .. },
                ) => {}
                Err(V4l2Error::Timeout { .. }) => break,
                Err(e) => return Err(e.into()),
            }
        }
        let mut last = None;
        for _ in 0..ring {
            match self.camera.capture_into(rgb, w, h, GRAB_TIMEOUT_MS) {
                Ok(_) => return Ok(()),
                Err(
                    e @ (V4l2Error::CorruptBuffer { .. }
                    | V4l2Error::ShortBuffer { .. }
                    | V4l2Error::BadMjpeg { .. }),
                ) => {
                    last = Some(e);
                }
                Err(e) => return Err(e.into()),
            }
        }
        Err(last.map_or_else(|| anyhow::anyhow!("no frame"), Into::into))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames of a counter: view k is filled with the byte k + 1.
    #[derive(Debug)]
    struct Counting {
        grabs: u8,
    }

    impl ViewSource for Counting {
        fn size_px(&self) -> (u32, u32) {
            (8, 6)
        }
        fn grab(&mut self, rgb: &mut [u8]) -> Result<()> {
            self.grabs += 1;
            rgb.fill(self.grabs);
            Ok(())
        }
    }

    fn grab(answers: &str, views: usize, dir: &Path) -> Result<(usize, Counting, String)> {
        let mut source = Counting { grabs: 0 };
        let mut prompt = Vec::new();
        let n = grab_views(
            &mut source,
            views,
            dir,
            &mut answers.as_bytes(),
            &mut prompt,
        )?;
        Ok((n, source, String::from_utf8(prompt).unwrap()))
    }

    fn view(dir: &Path, k: usize) -> image::RgbImage {
        image::open(dir.join(format!("view-{k:02}.png")))
            .unwrap()
            .to_rgb8()
    }

    #[test]
    fn enter_takes_a_view_q_stops_and_anything_else_asks_again() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("views");
        let (n, source, prompt) = grab("\n\nnope\n\nq\n\n", 10, &dir).unwrap();
        assert_eq!((n, source.grabs), (3, 3));
        for k in 0..3 {
            let img = view(&dir, k);
            assert_eq!(img.dimensions(), (8, 6));
            assert!(img.as_raw().iter().all(|&b| b == k as u8 + 1), "view {k}");
        }
        assert!(!dir.join("view-03.png").exists());
        assert!(prompt.contains("view 1/10:") && prompt.contains("view 4/10:"));
        assert!(prompt.contains("`nope`: Enter takes the view"));
        assert!(!prompt.contains("view 5/10:"), "{prompt}");
    }

    #[test]
    fn the_grab_ends_at_the_view_count_or_the_end_of_input() {
        let tmp = tempfile::tempdir().unwrap();
        let (n, _, prompt) = grab("\n\n\n\n", 2, &tmp.path().join("a")).unwrap();
        assert_eq!(n, 2);
        assert!(!prompt.contains("view 3/2"));
        let (n, _, _) = grab("\n", 5, &tmp.path().join("b")).unwrap();
        assert_eq!(n, 1);
    }

    #[test]
    fn a_folder_holding_files_is_refused_and_left_as_it_was() {
        let tmp = tempfile::tempdir().unwrap();
        std::fs::write(tmp.path().join("old.png"), b"x").unwrap();
        let err = grab("\n", 3, tmp.path()).unwrap_err().to_string();
        assert!(err.contains("holds old.png already"), "{err}");
        let names: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
    }

    #[test]
    fn sizes_parse_and_bad_ones_are_named() {
        assert_eq!(parse_size_px("2048x1536"), Ok((2048, 1536)));
        assert!(parse_size_px("2048").unwrap_err().contains("WIDTHxHEIGHT"));
        assert!(parse_size_px("0x10").unwrap_err().contains("\"0\""));
    }
}
