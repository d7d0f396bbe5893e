//! rt.toml's `[[process_faults]]` as a schedule: what the supervisor does to its processes, and
//! when. Pure (the supervisor passes the time since the start of the run and carries the
//! actions out), so the schedule is tested without processes.

use crate::config::{ms_to_ns, ProcessFaultConfig, ProcessFaultKind};

/// One thing the supervisor does now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    /// SIGKILL the process; start it again after `restart_after_ns` unless the supervisor's
    /// own restart policy does (estimators).
    Kill {
        process: String,
        restart_after_ns: u64,
    },
    /// SIGSTOP the process.
    Stop {
        process: String,
    },
    /// SIGCONT the process.
    Continue {
        process: String,
    },
    /// Start `stress-ng --cpu cpus` until `until_ns`.
    StartLoad {
        cpus: u32,
        for_ns: u64,
    },
    StopLoad,
    /// The recorder reads nothing for this long.
    PauseRecorder {
        for_ns: u64,
    },
}

impl Action {
    /// What the action does, in words (a recording's fault channel).
    pub fn describe(&self) -> String {
        match self {
            Self::Kill { process, .. } => format!("fault plan: kill {process}"),
            Self::Stop { process } => format!("fault plan: stop {process}"),
            Self::Continue { process } => format!("fault plan: continue {process}"),
            Self::StartLoad { cpus, for_ns } => format!(
                "fault plan: CPU load on {cpus} CPU(s) for {} ms",
                for_ns / 1_000_000
            ),
            Self::StopLoad => "fault plan: CPU load ends".into(),
            Self::PauseRecorder { for_ns } => {
                format!(
                    "fault plan: the recorder pauses for {} ms",
                    for_ns / 1_000_000
                )
            }
        }
    }
}

/// A start or an end of one fault.
#[derive(Debug, Clone, PartialEq)]
struct Event {
    at_ns: u64,
    /// How long the fault it starts lasts (0 for an end).
    for_ns: u64,
    action: Action,
}

/// The schedule of a run's process faults, consumed in time order.
#[derive(Debug, Clone, Default)]
pub struct ProcessFaults {
    /// Sorted by time, latest first (popped from the back).
    schedule: Vec<Event>,
    /// Faults started so far, by `kind process` (the fault matrix's "injected").
    pub injected: std::collections::BTreeMap<String, u64>,
    /// Each fault: (start, end as scheduled, both since the start of the run; `kind process`).
    /// A killed estimator's end is its kill: the supervisor's backoff decides its restart.
    pub events: Vec<(u64, u64, String)>,
}

fn s_to_ns(s: f64) -> u64 {
    ms_to_ns(s * 1e3)
}

impl ProcessFaults {
    pub fn new(faults: &[ProcessFaultConfig]) -> Self {
        let mut events = Vec::new();
        for f in faults {
            let process = f.process.clone().unwrap_or_default();
            let for_ns = s_to_ns(f.for_s);
            for at_s in f.times_s() {
                let at_ns = s_to_ns(at_s);
                let (start, end) = match f.kind {
                    ProcessFaultKind::Kill => (
                        Action::Kill {
                            process: process.clone(),
                            restart_after_ns: for_ns,
                        },
                        None,
                    ),
                    ProcessFaultKind::Stop => (
                        Action::Stop {
                            process: process.clone(),
                        },
                        Some(Action::Continue {
                            process: process.clone(),
                        }),
                    ),
                    ProcessFaultKind::Load => (
                        Action::StartLoad {
                            cpus: f.cpus,
                            for_ns,
                        },
                        Some(Action::StopLoad),
                    ),
                    ProcessFaultKind::SlowConsumer => (Action::PauseRecorder { for_ns }, None),
                };
                events.push(Event {
                    at_ns,
                    for_ns,
                    action: start,
                });
                if let Some(action) = end {
                    events.push(Event {
                        at_ns: at_ns + for_ns,
                        for_ns: 0,
                        action,
                    });
                }
            }
        }
        // Stable, then reversed for popping: a start stays before its end at the same time.
        events.sort_by_key(|e| e.at_ns);
        events.reverse();
        Self {
            schedule: events,
            injected: Default::default(),
            events: Vec::new(),
        }
    }

    /// The actions due at `since_start_ns`, in order.
    pub fn due(&mut self, since_start_ns: u64) -> Vec<Action> {
        let mut out = Vec::new();
        while self
            .schedule
            .last()
            .is_some_and(|e| e.at_ns <= since_start_ns)
        {
            let e = self.schedule.pop().expect("checked");
            let started = match &e.action {
                Action::Kill { process, .. } => Some(format!("kill {process}")),
                Action::Stop { process } => Some(format!("stop {process}")),
                Action::StartLoad { cpus, .. } => Some(format!("load {cpus} cpu")),
                Action::PauseRecorder { .. } => Some("slow_consumer".to_string()),
                Action::Continue { .. } | Action::StopLoad => None,
            };
            if let Some(name) = started {
                *self.injected.entry(name.clone()).or_default() += 1;
                self.events.push((e.at_ns, e.at_ns + e.for_ns, name));
            }
            out.push(e.action);
        }
        out
    }

    /// Whether every fault has started and ended.
    pub fn done(&self) -> bool {
        self.schedule.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fault(kind: ProcessFaultKind, process: Option<&str>, at_s: f64) -> ProcessFaultConfig {
        ProcessFaultConfig {
            kind,
            process: process.map(str::to_string),
            at_s,
            for_s: 0.5,
            repeat: 1,
            every_s: 0.0,
            cpus: 2,
        }
    }

    #[test]
    fn faults_start_and_end_in_time_order_and_are_counted() {
        let mut stop = fault(ProcessFaultKind::Stop, Some("control"), 2.0);
        stop.repeat = 2;
        stop.every_s = 1.0;
        let kill = fault(ProcessFaultKind::Kill, Some("infer-ibvs"), 1.0);
        let mut f = ProcessFaults::new(&[stop, kill]);
        assert!(f.due(999_999_999).is_empty());
        assert_eq!(
            f.due(1_000_000_000),
            [Action::Kill {
                process: "infer-ibvs".into(),
                restart_after_ns: 500_000_000
            }]
        );
        let stop_control = Action::Stop {
            process: "control".into(),
        };
        let cont_control = Action::Continue {
            process: "control".into(),
        };
        assert_eq!(
            f.due(2_600_000_000),
            [stop_control.clone(), cont_control.clone()]
        );
        assert!(!f.done());
        assert_eq!(f.due(10_000_000_000), [stop_control, cont_control]);
        assert!(f.done());
        assert_eq!(f.injected["stop control"], 2);
        assert_eq!(f.injected["kill infer-ibvs"], 1);
        let times: Vec<(u64, u64)> = f.events.iter().map(|(a, b, _)| (*a, *b)).collect();
        let s = 1_000_000_000;
        assert_eq!(
            times,
            [
                (s, s + s / 2),
                (2 * s, 2 * s + s / 2),
                (3 * s, 3 * s + s / 2)
            ]
        );
    }
}
