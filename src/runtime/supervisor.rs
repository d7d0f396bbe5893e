//! `hvs run`: starts plant, capture, the estimators a method needs and control as separate
//! processes of this binary, records the telemetry until the duration passes or SIGINT/SIGTERM
//! arrives, restarts a crashed estimator, then stops everything (control first, so the robot
//! holds its last command) and writes the run's files.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::Child as Process;
use std::time::Duration;

use super::hang_watch::HangWatch;
use super::mcap_tap::{McapTap, Note, RowFeed};
use super::process_faults::{Action, ProcessFaults};
use super::recorder::{self, Recorder, Recording};
use super::restart::{Backoff, RestartPolicy, Verdict};
use super::rt;
use super::status::StatusClock;
use super::{RuntimeError, RuntimeSetup};
use crate::config::{Actuator, Method};
use crate::io::mcap::FrameSelection;
use crate::io::report::runtime::RunRecord;

/// A child's fault log in the run's folder.
pub fn fault_log_name(child: &str) -> String {
    format!("faults-{child}.json")
}

/// How long a child gets to stop on SIGTERM before it is killed.
const STOP_GRACE: Duration = Duration::from_secs(1);
/// How long a child stopped by a fault plan gets to run after SIGCONT before SIGTERM follows.
const CONTINUE_BEFORE_TERM: Duration = Duration::from_millis(20);

/// One process of the runtime under supervision.
struct Child {
    name: &'static str,
    args: Vec<String>,
    /// Estimators are restarted when they die (with backoff, see [`Backoff`]); the others end
    /// the run.
    restart: bool,
    proc: Process,
    backoff: Option<Backoff>,
    /// Dead and to be started again at this time.
    restart_at_ns: Option<u64>,
    /// When it was last started (CLOCK_MONOTONIC).
    started_ns: u64,
    /// Its stdout, kept open when it was read (`hvs plant --serial` prints its line there).
    _stdout: Option<std::io::BufReader<std::process::ChildStdout>>,
    /// Stopped by a fault plan (SIGSTOP) and not continued yet.
    stopped: bool,
}

fn spawn(exe: &Path, args: &[String]) -> Result<Process, RuntimeError> {
    spawn_with(exe, args, std::process::Stdio::inherit())
}

/// Starts a child in its own process group (Ctrl-C in the terminal reaches only the supervisor,
/// which stops the children in order) that gets SIGTERM when the supervisor dies, however it
/// dies (`PR_SET_PDEATHSIG`).
fn spawn_with(
    exe: &Path,
    args: &[String],
    stdout: std::process::Stdio,
) -> Result<Process, RuntimeError> {
    use std::os::unix::process::CommandExt;
    // SAFETY: plain getter.
    let supervisor = unsafe { libc::getpid() };
    let mut command = std::process::Command::new(exe);
    command.args(args).stdout(stdout);
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        command.pre_exec(move || {
            if libc::setpgid(0, 0) != 0
                || libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            // The supervisor died before the line above: nobody would stop this child.
            if libc::getppid() != supervisor {
                libc::_exit(1);
            }
            Ok(())
        });
    }
    command.spawn().map_err(|source| RuntimeError::Spawn {
        command: format!("{} {}", exe.display(), args.join(" ")),
        source,
    })
}

fn stop_child(c: &mut Child, within: Duration) {
    if c.proc.try_wait().ok().flatten().is_some() {
        return;
    }
    // A stopped child (a fault plan's hang) must run to handle SIGTERM. Only then: SIGCONT and
    // SIGTERM pending together are delivered in signal-number order, SIGTERM first, and the
    // SIGCONT after it would then be the last signal the child's handler saw (iceoryx2 keeps
    // only the last), losing the termination request.
    if c.stopped {
        signal(c, libc::SIGCONT);
        c.stopped = false;
        std::thread::sleep(CONTINUE_BEFORE_TERM);
    }
    signal(c, libc::SIGTERM);
    let t0 = std::time::Instant::now();
    while t0.elapsed() < within {
        if c.proc.try_wait().ok().flatten().is_some() {
            return;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    tracing::warn!("{} did not stop within {within:?}; killing it", c.name);
    let _ = c.proc.kill();
    let _ = c.proc.wait();
}

/// Sends `sig` to a child that is still running (not reaped: its pid is still its own).
fn signal(c: &mut Child, sig: i32) {
    if c.restart_at_ns.is_none() && c.proc.try_wait().ok().flatten().is_none() {
        // SAFETY: kill(2) on our own, unreaped child's pid.
        unsafe { libc::kill(c.proc.id() as i32, sig) };
    }
}

/// Carries out one action of the fault plan's schedule.
fn inject(
    action: Action,
    children: &mut [Child],
    load: &mut Option<Process>,
    paused_until_ns: &mut u64,
) -> Result<(), RuntimeError> {
    let now = rt::monotonic_ns();
    let find =
        |children: &mut [Child], name: &str| children.iter_mut().position(|c| c.name == name);
    match action {
        Action::Kill {
            process,
            restart_after_ns,
        } => {
            if let Some(k) = find(children, &process) {
                let c = &mut children[k];
                tracing::warn!("fault plan: killing {}", c.name);
                signal(c, libc::SIGKILL);
                let _ = c.proc.wait();
                if !c.restart && c.restart_at_ns.is_none() {
                    c.restart_at_ns = Some(now + restart_after_ns);
                }
            }
        }
        Action::Stop { process } | Action::Continue { process }
            if find(children, &process).is_none() => {}
        Action::Stop { process } => {
            let k = find(children, &process).expect("checked");
            tracing::warn!("fault plan: stopping {process}");
            signal(&mut children[k], libc::SIGSTOP);
            children[k].stopped = true;
        }
        Action::Continue { process } => {
            let k = find(children, &process).expect("checked");
            tracing::warn!("fault plan: continuing {process}");
            signal(&mut children[k], libc::SIGCONT);
            children[k].stopped = false;
        }
        Action::StartLoad { cpus, for_ns } => {
            let args = vec![
                "--cpu".to_string(),
                cpus.to_string(),
                "--timeout".to_string(),
                format!("{}s", for_ns.div_ceil(1_000_000_000).max(1)),
                "--quiet".to_string(),
            ];
            tracing::warn!("fault plan: stress-ng {}", args.join(" "));
            *load = Some(spawn_with(
                Path::new("stress-ng"),
                &args,
                std::process::Stdio::null(),
            )?);
        }
        Action::StopLoad => stop_load(load),
        Action::PauseRecorder { for_ns } => {
            tracing::warn!(
                "fault plan: the recorder pauses for {} ms",
                for_ns / 1_000_000
            );
            *paused_until_ns = now + for_ns;
        }
    }
    Ok(())
}

/// Ends the fault plan's CPU load, if any.
fn stop_load(load: &mut Option<Process>) {
    if let Some(mut p) = load.take() {
        // SAFETY: kill(2) on the process group of our own child (its own group).
        unsafe { libc::kill(-(p.id() as i32), libc::SIGKILL) };
        let _ = p.wait();
    }
}

/// The arguments of subcommand `sub` of this instance, then `extra`.
fn base_args(rt_cfg: &RuntimeSetup, sub: &str, extra: &[&str]) -> Vec<String> {
    let mut v = vec![
        sub.to_string(),
        "--config".to_string(),
        rt_cfg.file.display().to_string(),
        "--instance".to_string(),
        rt_cfg.rt.instance.clone(),
    ];
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

/// The command lines of the processes `method` needs besides the actuator side: (name,
/// arguments, restart when it dies).
fn process_specs(
    rt_cfg: &RuntimeSetup,
    method: Method,
    out: &Path,
    timing_path: &Path,
    record: Option<&Path>,
) -> Vec<(&'static str, Vec<String>, bool)> {
    let base = |sub: &str, extra: &[&str]| base_args(rt_cfg, sub, extra);
    // What each injects of a fault plan and refuses of the frames.
    let log = |name: &str| out.join(fault_log_name(name)).display().to_string();
    let mut specs = vec![(
        "capture",
        base("capture", &["--fault-log", &log("capture")]),
        false,
    )];
    if method.uses_ibvs() {
        let args = base(
            "infer",
            &["--method", "ibvs", "--fault-log", &log("infer-ibvs")],
        );
        specs.push(("infer-ibvs", args, true));
    }
    if method.uses_dlbvs() {
        let args = base(
            "infer",
            &["--method", "dlbvs", "--fault-log", &log("infer-dlbvs")],
        );
        specs.push(("infer-dlbvs", args, true));
    }
    let timing = timing_path.display().to_string();
    let mut control = vec!["--method", method.name(), "--timing-out", &timing];
    let record = record.map(|r| r.display().to_string());
    if let Some(r) = &record {
        control.extend(["--record", r]);
    }
    specs.push(("control", base("control", &control), false));
    specs
}

/// Restarts dead estimators when their backoff says so; the first other child that exited, or
/// an estimator in a crash loop, ends the run.
fn check_children(
    exe: &Path,
    children: &mut [Child],
    restarts: &mut u64,
) -> Result<Option<RuntimeError>, RuntimeError> {
    let now = rt::monotonic_ns();
    for c in children.iter_mut() {
        if let Some(t) = c.restart_at_ns {
            if now >= t {
                c.proc = spawn(exe, &c.args)?;
                c.stopped = false;
                c.restart_at_ns = None;
                c.started_ns = now;
                if let Some(b) = c.backoff.as_mut() {
                    b.started(now);
                }
                // Others are started again only after an injected crash (a fault plan).
                if c.restart {
                    *restarts += 1;
                }
            }
            continue;
        }
        let Ok(Some(status)) = c.proc.try_wait() else {
            continue;
        };
        let Some(backoff) = c.backoff.as_mut().filter(|_| c.restart) else {
            return Ok(Some(RuntimeError::ChildExited {
                child: c.name,
                status,
            }));
        };
        match backoff.died(now) {
            Verdict::RestartAt(t) => {
                tracing::warn!(
                    "run: {} exited ({status}); restarting it in {} ms",
                    c.name,
                    (t - now) / 1_000_000
                );
                c.restart_at_ns = Some(t);
            }
            Verdict::GiveUp { crashes_in_a_row } => {
                return Ok(Some(RuntimeError::CrashLoop {
                    child: c.name,
                    crashes_in_a_row,
                    status,
                }))
            }
        }
    }
    Ok(None)
}

/// rt.toml's `[supervisor]` in nanoseconds.
fn restart_policy(rt_cfg: &RuntimeSetup) -> RestartPolicy {
    let s = &rt_cfg.rt.supervisor;
    RestartPolicy {
        delay_ns: crate::config::ms_to_ns(s.restart_delay_ms),
        max_delay_ns: crate::config::ms_to_ns(s.restart_delay_max_ms),
        max_quick_restarts: s.max_quick_restarts,
        healthy_after_ns: (s.healthy_after_s * 1e9) as u64,
    }
}

/// The actuator side: the simulated plant, or the servo bus (the emulator behind a pty unless
/// rt.toml names a port, and `hvs actuate` on it).
fn start_actuator(
    rt_cfg: &RuntimeSetup,
    exe: &Path,
    bus_timing_path: &Path,
    fault_log: &Path,
    base: impl Fn(&str, &[&str]) -> Vec<String>,
) -> Result<Vec<Child>, RuntimeError> {
    let child = |name, args: Vec<String>, proc, stdout| Child {
        name,
        args,
        restart: false,
        proc,
        backoff: None,
        restart_at_ns: None,
        started_ns: rt::monotonic_ns(),
        _stdout: stdout,
        stopped: false,
    };
    let log = fault_log.display().to_string();
    if rt_cfg.rt.actuator == Actuator::Sim {
        let args = base("plant", &["--fault-log", &log]);
        let proc = spawn(exe, &args)?;
        return Ok(vec![child("plant", args, proc, None)]);
    }
    let mut children = Vec::new();
    let port: PathBuf = match &rt_cfg.rt.dynamixel.port {
        Some(p) => p.clone(),
        None => {
            let args = base("plant", &["--serial", "--fault-log", &log]);
            let mut proc = spawn_with(exe, &args, std::process::Stdio::piped())?;
            let mut out = std::io::BufReader::new(proc.stdout.take().expect("piped"));
            let mut line = String::new();
            let read = out.read_line(&mut line);
            let path = line.trim().strip_prefix("serial bus: ").map(PathBuf::from);
            children.push(child("plant", args, proc, Some(out)));
            match (read, path) {
                (Ok(_), Some(p)) => p,
                _ => {
                    stop_all(&mut children);
                    return Err(RuntimeError::NoSerialLine { line });
                }
            }
        }
    };
    let port_arg = port.display().to_string();
    let timing = bus_timing_path.display().to_string();
    let args = base("actuate", &["--port", &port_arg, "--timing-out", &timing]);
    let proc = spawn(exe, &args)?;
    children.push(child("actuate", args, proc, None));
    Ok(children)
}

/// The supervised children: stopped in order when dropped, so that every way out of
/// [`run`] (an error, a panic) stops the whole tree.
struct Tree(Vec<Child>);

impl Drop for Tree {
    fn drop(&mut self) {
        stop_all(&mut self.0);
    }
}

/// Stops the children, control first (the actuator side keeps the last command it received).
fn stop_all(children: &mut [Child]) {
    for name in [
        "control",
        "infer-ibvs",
        "infer-dlbvs",
        "capture",
        "actuate",
        "plant",
    ] {
        if let Some(c) = children.iter_mut().find(|c| c.name == name) {
            stop_child(c, STOP_GRACE);
        }
    }
}

/// Runs `method` for `duration_s` and writes telemetry.csv, summary.json and plot.png into
/// `out`.
pub fn run(
    rt_cfg: &RuntimeSetup,
    method: Method,
    duration_s: f64,
    out: &Path,
) -> Result<RunRecord, RuntimeError> {
    run_recording(rt_cfg, method, duration_s, out, &Recordings::default())
}

/// What a run records beyond its telemetry.
#[derive(Debug, Clone, Default)]
pub struct Recordings {
    /// The control process records its task's inputs and outputs into `record/control-N`
    /// (`hvs run --record`, `hvs replay`).
    pub record: Option<PathBuf>,
    /// An MCAP file of the run (`hvs run --mcap`) and the frames it keeps.
    pub mcap: Option<(PathBuf, FrameSelection)>,
}

/// [`run`], with the recordings `recordings` asks for.
pub fn run_recording(
    rt_cfg: &RuntimeSetup,
    method: Method,
    duration_s: f64,
    out: &Path,
    recordings: &Recordings,
) -> Result<RunRecord, RuntimeError> {
    let record = recordings.record.as_deref();
    let exe = std::env::current_exe().map_err(|source| RuntimeError::Io {
        path: "/proc/self/exe".into(),
        op: "find this program",
        source,
    })?;
    std::fs::create_dir_all(out).map_err(|source| RuntimeError::Io {
        path: out.to_path_buf(),
        op: "create the output folder",
        source,
    })?;
    let _lock = super::instance_lock::acquire(&rt_cfg.rt.instance)?;
    let (recorder, hang_watch) = open_services(rt_cfg, method)?;
    let mut journal = recorder::Journal::create(out)?;
    let timing_path = out.join("control-timing.json");
    let tap = match &recordings.mcap {
        Some((path, frames)) => Some(McapTap::start(
            rt_cfg,
            path,
            *frames,
            about(rt_cfg, method),
        )?),
        None => None,
    };
    let mut tree = start_tree(rt_cfg, method, &exe, out, &timing_path, record)?;
    let mut watch = Supervision::new(rt_cfg, hang_watch, tap, out);
    let mut failure = None;
    while recorder.keep_running() && watch.elapsed_s() < duration_s {
        watch.step(&recorder, &mut journal, &mut tree.0)?;
        failure = check_children(&exe, &mut tree.0, &mut watch.restarts)?;
        if failure.is_some() {
            break;
        }
    }
    stop_load(&mut watch.load);
    stop_all(&mut tree.0);
    // Children killed during the run (a fault plan's SIGKILL, a hung estimator) left their
    // nodes' resources behind: the run removes them as it ends rather than the next one.
    match super::ports::cleanup_dead_nodes() {
        Ok(0) => {}
        Ok(n) => tracing::info!("run: removed the resources of {n} dead node(s)"),
        Err(e) => tracing::warn!("run: dead nodes not cleaned up: {e}"),
    }
    recorder.drain(&mut watch.rec)?;
    let (rec, end, tap) = watch.end(failure.as_ref());
    // A recording that cannot be finished (a full disk) does not keep the run's own files from
    // being written; the run then fails with its error.
    let mcap = tap.map(|(tap, mut feed)| {
        // The last rows are final now: nothing comes after them.
        feed.hand(&tap, &rec, rt_cfg.rt.target_q_mm, true);
        tap.finish().map(|r| {
            tracing::info!(
                "run: MCAP recording: {} decisions, {} frames seen, {} missed",
                r.decisions,
                r.frames_seen,
                r.frames_missed
            );
        })
    });
    // A failed run still writes what it recorded, with the reason; then it fails.
    journal.append(&rec, None)?;
    let record = recorder::finish(rt_cfg, method, &rec, end, &timing_path, out)?;
    journal.remove();
    match (failure, mcap) {
        (Some(f), _) => Err(f),
        (None, Some(Err(e))) => Err(e),
        (None, _) => Ok(record),
    }
}

/// The MCAP file's `hvs` metadata: what ran, towards what.
fn about(rt_cfg: &RuntimeSetup, method: Method) -> std::collections::BTreeMap<String, String> {
    let t = rt_cfg.rt.target_q_mm;
    let s = rt_cfg.rt.plant.start_q_mm;
    std::collections::BTreeMap::from([
        ("config".to_string(), rt_cfg.file.display().to_string()),
        ("instance".to_string(), rt_cfg.rt.instance.clone()),
        ("method".to_string(), method.name().to_string()),
        ("start_q_mm".to_string(), format!("{}, {}", s[0], s[1])),
        ("target_q_mm".to_string(), format!("{}, {}", t[0], t[1])),
        ("clock".to_string(), "CLOCK_MONOTONIC".to_string()),
    ])
}

/// Opens every service the supervisor uses before the first child starts: a stop request after
/// that point ends the run through the one path of [`run_recording`], which stops and records.
fn open_services(
    rt_cfg: &RuntimeSetup,
    method: Method,
) -> Result<(Recorder, HangWatch), RuntimeError> {
    Recorder::open(rt_cfg)
        .and_then(|r| {
            Ok((
                r,
                HangWatch::new(rt_cfg, method, super::ports::Opening::OrCreate)?,
            ))
        })
        .map_err(|source| match super::ports::take_stop_request() {
            true => RuntimeError::StoppedWhileStarting {
                source: Box::new(source),
            },
            false => source,
        })
}

/// Starts the actuator (simulated plant or servo bridge), then every other process of the run.
fn start_tree(
    rt_cfg: &RuntimeSetup,
    method: Method,
    exe: &Path,
    out: &Path,
    timing_path: &Path,
    record: Option<&Path>,
) -> Result<Tree, RuntimeError> {
    // The servo bridge's timing and fault counts (when the actuator is a servo bus).
    let mut tree = Tree(start_actuator(
        rt_cfg,
        exe,
        &out.join("bus-timing.json"),
        &out.join("faults-plant.json"),
        |sub, extra| base_args(rt_cfg, sub, extra),
    )?);
    for (name, args, restart) in process_specs(rt_cfg, method, out, timing_path, record) {
        let proc = spawn(exe, &args)?;
        tree.0.push(Child {
            name,
            args,
            restart,
            proc,
            backoff: restart.then(|| Backoff::new(restart_policy(rt_cfg), rt::monotonic_ns())),
            restart_at_ns: None,
            started_ns: rt::monotonic_ns(),
            _stdout: None,
            stopped: false,
        });
    }
    Ok(tree)
}

/// The supervisor's state over a run: the telemetry recorded so far, the fault plan's
/// process faults, the hang watch, the status line.
struct Supervision {
    t0_ns: u64,
    rec: Recording,
    restarts: u64,
    faults: ProcessFaults,
    hang_watch: HangWatch,
    load: Option<Process>,
    paused_until_ns: u64,
    status: StatusClock,
    /// The MCAP recorder, and the rows it was handed.
    tap: Option<(McapTap, RowFeed)>,
    /// Estimator restarts the recorder was told of.
    restarts_noted: u64,
    target_q_mm: [f64; 2],
    /// Capture's fault log (written through): the camera's dropped and bad frames.
    capture_log: PathBuf,
}

impl Supervision {
    fn new(rt_cfg: &RuntimeSetup, hang_watch: HangWatch, tap: Option<McapTap>, out: &Path) -> Self {
        let t0_ns = rt::monotonic_ns();
        Self {
            t0_ns,
            rec: Recording::new(rt_cfg.rt.plant.start_q_mm),
            restarts: 0,
            faults: ProcessFaults::new(&rt_cfg.rt.process_faults),
            hang_watch,
            load: None,
            paused_until_ns: 0,
            status: StatusClock::new(t0_ns, rt_cfg),
            tap: tap.map(|t| (t, RowFeed::default())),
            restarts_noted: 0,
            target_q_mm: rt_cfg.rt.target_q_mm,
            capture_log: out.join(fault_log_name("capture")),
        }
    }

    fn elapsed_s(&self) -> f64 {
        (rt::monotonic_ns() - self.t0_ns) as f64 * 1e-9
    }

    /// One turn of the loop: the process faults that are due, the telemetry that arrived
    /// (written through to the journal), hung estimators killed, the status line each second.
    fn step(
        &mut self,
        recorder: &Recorder,
        journal: &mut recorder::Journal,
        children: &mut [Child],
    ) -> Result<(), RuntimeError> {
        for action in self.faults.due(rt::monotonic_ns() - self.t0_ns) {
            self.note_fault(action.describe());
            inject(action, children, &mut self.load, &mut self.paused_until_ns)?;
        }
        if self.restarts > self.restarts_noted {
            self.restarts_noted = self.restarts;
            self.note_fault(format!("estimator restarted ({} so far)", self.restarts));
        }
        if rt::monotonic_ns() < self.paused_until_ns {
            // A slow telemetry consumer (fault plan): the samples queue up meanwhile.
            std::thread::sleep(Duration::from_millis(5));
        } else {
            recorder.wait()?;
            recorder.drain(&mut self.rec)?;
            journal.append(&self.rec, Some(rt::monotonic_ns()))?;
            if let Some((tap, feed)) = self.tap.as_mut() {
                feed.hand(tap, &self.rec, self.target_q_mm, false);
            }
        }
        let now = rt::monotonic_ns();
        let running = |name: &str| {
            (children.iter())
                .find(|c| c.name == name && c.restart_at_ns.is_none())
                .map(|c| c.started_ns)
        };
        for hung in self.hang_watch.check(now, running)? {
            self.note_fault(format!("{hung} hung: killed"));
            if let Some(c) = children.iter_mut().find(|c| c.name == hung) {
                let _ = c.proc.kill();
                let _ = c.proc.wait();
            }
        }
        if self.status.due(now) {
            let mut counts = self.hang_watch.take_counts();
            counts.camera = super::fault_log::camera_frames(&self.capture_log);
            let line = self.status.line(now, &self.rec, &counts);
            println!("{line}");
            if let Some((tap, _)) = &self.tap {
                tap.note(Note::Status { t_ns: now, line });
            }
        }
        Ok(())
    }

    /// Tells the MCAP recorder (if any) of a fault now.
    fn note_fault(&self, what: String) {
        if let Some((tap, _)) = &self.tap {
            let t_ns = rt::monotonic_ns();
            tap.note(Note::Fault { t_ns, what });
        }
    }

    /// The recording, how the run ended, and the MCAP recorder with the rows it was handed.
    fn end(
        self,
        failure: Option<&RuntimeError>,
    ) -> (Recording, recorder::RunEnd, Option<(McapTap, RowFeed)>) {
        let t0 = self.t0_ns;
        let end = recorder::RunEnd {
            process_faults: self.faults.injected,
            process_fault_events: (self.faults.events.into_iter())
                .map(|(a, b, name)| (t0 + a, t0 + b, name))
                .collect(),
            estimator_restarts: self.restarts,
            estimator_hangs: self.hang_watch.hangs,
            duration_s: (rt::monotonic_ns() - t0) as f64 * 1e-9,
            failure: failure.map(ToString::to_string),
        };
        (self.rec, end, self.tap)
    }
}
