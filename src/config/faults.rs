//! Fault plans beyond the frames (`rt-config/faults/*.toml`, rt.toml's `[[process_faults]]`):
//! what `hvs run`'s supervisor does to its own processes on a schedule, and the checks shared by
//! the frame faults of a scenario and of rt.toml.

use std::path::PathBuf;

use serde::Deserialize;

use super::{Checker, ConfigError, FrameFaultConfig, FrameFaultKind};

/// The processes of `hvs run` a fault may hit.
pub const PROCESSES: [&str; 6] = [
    "capture",
    "infer-ibvs",
    "infer-dlbvs",
    "control",
    "plant",
    "actuate",
];

/// Longest schedule of a process fault (a day).
const MAX_FAULT_TIME_S: f64 = 86_400.0;

/// What the supervisor does to a process at `at_s` after the start of the run, `repeat` times
/// `every_s` apart.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ProcessFaultKind {
    /// SIGKILL (a crash). Estimators are restarted by the supervisor's backoff; any other
    /// process is started again `for_s` later, as an operator or systemd would.
    Kill,
    /// SIGSTOP for `for_s`, then SIGCONT (a hang: a deadlock, a stalled driver).
    Stop,
    /// `stress-ng --cpu <cpus>` for `for_s` (CPU load from elsewhere on the PC).
    Load,
    /// The recorder (the telemetry consumer) reads nothing for `for_s`.
    SlowConsumer,
}

impl ProcessFaultKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Kill => "kill",
            Self::Stop => "stop",
            Self::Load => "load",
            Self::SlowConsumer => "slow_consumer",
        }
    }
}

/// One process fault of rt.toml's `[[process_faults]]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProcessFaultConfig {
    pub kind: ProcessFaultKind,
    /// One of [`PROCESSES`] (kill, stop); absent for load and slow_consumer.
    #[serde(default)]
    pub process: Option<String>,
    pub at_s: f64,
    /// How long it lasts (stop, load, slow_consumer) or until a killed process other than an
    /// estimator is started again (kill).
    #[serde(default)]
    pub for_s: f64,
    #[serde(default = "one")]
    pub repeat: u32,
    #[serde(default)]
    pub every_s: f64,
    /// CPUs stress-ng loads (load).
    #[serde(default = "one")]
    pub cpus: u32,
}

fn one() -> u32 {
    1
}

impl ProcessFaultConfig {
    /// The times (s after the start) at which it hits.
    pub fn times_s(&self) -> impl Iterator<Item = f64> + '_ {
        (0..self.repeat).map(|k| self.at_s + f64::from(k) * self.every_s)
    }

    /// A one-line description, as the fault matrix shows it.
    pub fn describe(&self) -> String {
        let what = self.process.as_deref().unwrap_or("");
        let times = if self.repeat > 1 {
            format!(" x{} every {} s", self.repeat, self.every_s)
        } else {
            String::new()
        };
        let lasting = if self.for_s > 0.0 {
            format!(" for {} s", self.for_s)
        } else {
            String::new()
        };
        format!(
            "{} {what} at {} s{lasting}{times}",
            self.kind.name(),
            self.at_s
        )
        .replace("  ", " ")
    }
}

/// The process faults of rt.toml.
pub(crate) fn check_process_faults(
    c: &Checker<'_>,
    faults: &[ProcessFaultConfig],
) -> Result<(), ConfigError> {
    for (i, f) in faults.iter().enumerate() {
        let field = |name: &str| format!("process_faults[{i}].{name}");
        let needs_process = matches!(f.kind, ProcessFaultKind::Kill | ProcessFaultKind::Stop);
        match (&f.process, needs_process) {
            (Some(p), true) if PROCESSES.contains(&p.as_str()) => {}
            (None, false) => {}
            (p, true) => {
                return Err(c.error(
                    &field("process"),
                    p.as_deref().unwrap_or("(none)"),
                    PROCESSES.join(", "),
                ))
            }
            (Some(p), false) => {
                return Err(c.error(
                    &field("process"),
                    p,
                    format!("none: {} hits no process", f.kind.name()),
                ))
            }
        }
        c.range(&field("at_s"), f.at_s, 0.0, MAX_FAULT_TIME_S)?;
        c.range(&field("for_s"), f.for_s, 0.0, MAX_FAULT_TIME_S)?;
        c.range(&field("every_s"), f.every_s, 0.0, MAX_FAULT_TIME_S)?;
        c.range_u64(&field("repeat"), f.repeat.into(), 1, 1_000)?;
        c.range_u64(&field("cpus"), f.cpus.into(), 1, 1_024)?;
        if f.repeat > 1 && f.every_s <= f.for_s {
            return Err(c.error(
                &field("every_s"),
                f.every_s,
                format!("more than for_s ({}): one fault at a time", f.for_s),
            ));
        }
    }
    Ok(())
}

/// Windows, probabilities and sizes of frame faults (a scenario's or rt.toml's).
pub(crate) fn check_frame_faults(
    c: &Checker<'_>,
    faults: &[FrameFaultConfig],
) -> Result<(), ConfigError> {
    let max = crate::core::frame_faults::MAX_PLANNED_FAULTS;
    if faults.len() > max {
        return Err(c.error(
            "frame_faults",
            faults.len(),
            format!("at most {max} faults"),
        ));
    }
    for (i, f) in faults.iter().enumerate() {
        let field = |name: &str| format!("frame_faults[{i}].{name}");
        if f.from_iteration < 1 || f.to_iteration < f.from_iteration {
            return Err(c.error(
                &field("to_iteration"),
                f.to_iteration,
                format!(">= from_iteration ({}) >= 1", f.from_iteration),
            ));
        }
        c.range(&field("probability"), f.probability, 0.0, 1.0)?;
        let size = match f.kind {
            FrameFaultKind::Late => Some(("delay_ms", f.delay_ms)),
            FrameFaultKind::Absurd => Some(("dq_mm", f.dq_mm)),
            FrameFaultKind::FutureDated => Some(("ahead_ms", f.ahead_ms)),
            _ => None,
        };
        if let Some((name, v)) = size {
            c.range_open_min(&field(name), v, 0.0, 1e6)?;
        }
    }
    Ok(())
}

/// A fault plan for real processes (`mode = "rt"`): a runtime config, changed by `rt` (merged
/// into it: frame faults, process faults, a disturbance, a serial fault), run with `method` for
/// `duration_s`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RtPlanFile {
    pub name: String,
    pub description: String,
    pub mode: PlanMode,
    /// The runtime config it starts from, relative to the plan.
    pub base: PathBuf,
    pub method: super::Method,
    pub duration_s: f64,
    /// Merged into the base config, table by table.
    #[serde(default)]
    pub rt: toml::Table,
}

/// Where a plan runs: the lockstep simulator or real processes.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PlanMode {
    #[default]
    Sim,
    Rt,
}

impl PlanMode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::Rt => "rt",
        }
    }
}

/// The `mode` of the plan in `path` (absent: sim), read before the plan is parsed as one or the
/// other.
pub fn plan_mode(path: &std::path::Path) -> Result<PlanMode, ConfigError> {
    #[derive(Deserialize)]
    struct ModeOnly {
        #[serde(default)]
        mode: PlanMode,
    }
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        file: path.to_path_buf(),
        source,
    })?;
    Ok(super::parse_toml::<ModeOnly>(path, &text)?.mode)
}

impl RtPlanFile {
    /// Reads and checks an rt plan.
    pub fn load(path: &std::path::Path) -> Result<Self, ConfigError> {
        let plan: Self = super::load_toml(path)?;
        let c = Checker { file: path };
        c.name("name", &plan.name)?;
        c.range_open_min("duration_s", plan.duration_s, 0.0, 3_600.0)?;
        Ok(plan)
    }

    /// The base config (relative to the plan in `plan_path`) with this plan's `rt` merged into
    /// it, `config_dir` made absolute and an instance of the plan's own (`faults-<name>`), so a
    /// plan never joins another run's services. Returns the base's path too.
    pub fn merged(
        &self,
        plan_path: &std::path::Path,
    ) -> Result<(toml::Table, PathBuf), ConfigError> {
        use std::path::Path;
        let base_path = plan_path
            .parent()
            .unwrap_or(Path::new("."))
            .join(&self.base);
        let text = std::fs::read_to_string(&base_path).map_err(|source| ConfigError::Io {
            file: base_path.clone(),
            source,
        })?;
        let mut table: toml::Table = super::parse_toml(&base_path, &text)?;
        let config_dir = table
            .get("config_dir")
            .and_then(|d| d.as_str())
            .unwrap_or(".");
        let config_dir = base_path
            .parent()
            .unwrap_or(Path::new("."))
            .join(config_dir);
        let config_dir = std::path::absolute(&config_dir).map_err(|source| ConfigError::Io {
            file: config_dir.clone(),
            source,
        })?;
        merge(&mut table, &self.rt);
        table.insert(
            "config_dir".into(),
            toml::Value::String(config_dir.display().to_string()),
        );
        table.insert(
            "instance".into(),
            toml::Value::String(format!("faults-{}", self.name)),
        );
        Ok((table, base_path))
    }
}

/// Merges `overlay` into `base`, table by table (anything else is replaced).
fn merge(base: &mut toml::Table, overlay: &toml::Table) {
    for (k, v) in overlay {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}
