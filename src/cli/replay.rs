//! `hvs replay DIR`: re-runs a recorded control task (`hvs run --record DIR`) from its inputs
//! and checks that its commands and decisions come out byte for byte as recorded; with
//! `--config other-controller.toml`, re-runs the inputs through changed limits and gains
//! (what-if) and reports what changed.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use hvs::config::ControllerConfig;
use hvs::core::control_record::{compare, replay, Comparison, TaskSetup, OUTPUTS_FILE};
use hvs::io::record_reader::{self, Record};
use hvs::io::report;

/// Re-execute a recorded control task (`hvs run --record DIR`) from its inputs: its command
/// stream and decisions must come out byte for byte as recorded (exit status 1 if not). With
/// --config, a what-if: the recorded inputs through another controller.toml's arbiter limits
/// and gains ([hybrid], [ibvs], [dlbvs]); open-loop (the recorded estimates are what the camera
/// saw of the recorded commands), with a report of the differences.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The record (`hvs run --record DIR`), or one control-N folder of it.
    pub dir: PathBuf,
    /// A controller.toml to replay through instead of the recorded settings (what-if).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the replayed outputs and the what-if report go (default DIR/replay).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The record's setup with `c`'s arbiter limits (its policy and tendon limit kept).
fn what_if_setup(recorded: &TaskSetup, c: &ControllerConfig) -> TaskSetup {
    let a = recorded.arbiter;
    TaskSetup {
        arbiter: c.hybrid.arbiter(a.policy, a.tendon_limit_mm),
        ..*recorded
    }
}

fn what_if_markdown(config: &Path, rows: &[(String, Comparison)]) -> String {
    let mut md = format!(
        "# What-if replay through {}\n\nOpen-loop: the recorded estimates (what the camera saw \
         of the recorded commands) through the changed limits and gains.\n\n\
         | record | cycles | decisions | differing | first at cycle | IBVS rec / what-if | \
         DLBVS rec / what-if | held rec / what-if | final command rec (mm) | final command \
         what-if (mm) | max command diff (mm) |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        config.display()
    );
    for (name, c) in rows {
        md.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} / {} | {} / {} | {} / {} | ({:.4}, {:.4}) | ({:.4}, {:.4}) | {:.4} |\n",
            c.cycles,
            c.decisions[0],
            c.differing_decisions,
            c.first_difference_cycle.map_or("-".into(), |n| n.to_string()),
            c.ibvs[0],
            c.ibvs[1],
            c.dlbvs[0],
            c.dlbvs[1],
            c.held_or_stopped[0],
            c.held_or_stopped[1],
            c.final_command_mm[0][0],
            c.final_command_mm[0][1],
            c.final_command_mm[1][0],
            c.final_command_mm[1][1],
            c.max_command_difference_mm,
        ));
    }
    md
}

/// Replays one record as recorded; whether it came out identical.
fn replay_identical(r: &Record, out: &Path) -> Result<bool> {
    let replayed = replay(&r.info.setup, &r.inputs, None);
    let path = out.join(OUTPUTS_FILE);
    report::write_atomic(&path, replayed.as_bytes())?;
    let name = r.dir.display();
    let c = compare(&r.outputs, &replayed)?;
    if replayed == r.outputs {
        println!(
            "{name}: identical ({} cycles, {} decisions, {} bytes): {}",
            c.cycles,
            c.decisions[0],
            replayed.len(),
            path.display()
        );
        return Ok(true);
    }
    let line = c.first_difference_line.unwrap_or(0);
    let nth = |t: &str| {
        t.lines()
            .nth(line.saturating_sub(1))
            .unwrap_or("(end)")
            .to_string()
    };
    println!(
        "{name}: DIFFERENT from line {line} (cycle {:?}): recorded {:?}, replayed {:?}",
        c.first_difference_cycle,
        nth(&r.outputs),
        nth(&replayed)
    );
    Ok(false)
}

pub fn run(args: Args) -> Result<()> {
    let dirs = record_reader::record_dirs(&args.dir)?;
    let out_root = args.out.unwrap_or_else(|| args.dir.join("replay"));
    let what_if = args
        .config
        .as_ref()
        .map(|p| hvs::config::load_validated::<ControllerConfig>(p).map(|c| (p, c)))
        .transpose()?;
    let (mut identical, mut rows) = (true, Vec::new());
    for dir in &dirs {
        let r = record_reader::load(dir)?;
        let name = dir
            .file_name()
            .map_or("record".into(), |n| n.to_string_lossy().into_owned());
        let out = out_root.join(&name);
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        match &what_if {
            None => identical &= replay_identical(&r, &out)?,
            Some((_, c)) => {
                let replayed = replay(
                    &what_if_setup(&r.info.setup, c),
                    &r.inputs,
                    Some(&c.step_law()),
                );
                report::write_atomic(&out.join(OUTPUTS_FILE), replayed.as_bytes())?;
                rows.push((name, compare(&r.outputs, &replayed)?));
            }
        }
    }
    if let Some((path, _)) = &what_if {
        let md = what_if_markdown(path, &rows);
        print!("{md}");
        report::write_atomic(&out_root.join("whatif.md"), md.as_bytes())?;
        report::write_json(&out_root.join("whatif.json"), &rows)?;
        println!("report in {}", out_root.join("whatif.md").display());
    }
    if !identical {
        bail!(
            "the replay of {} differs from its record",
            args.dir.display()
        );
    }
    Ok(())
}
