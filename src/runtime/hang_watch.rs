//! The supervisor's watch on the estimators' output: one that published nothing for
//! `[supervisor] hang_after_ms` (past its start-up grace) is hung (SIGSTOP, a deadlock, an
//! endless loop) and is to be killed, so that the crash path restarts it. It also counts the
//! estimates, for the status line.

use super::ports::{self, EstimateMsg, IpcNode, Subscriber};
use super::{Runtime, RuntimeError};
use crate::config::Method;

struct Watched {
    child: &'static str,
    service: String,
    sub: Subscriber<EstimateMsg>,
    /// When its newest estimate arrived (0: none yet).
    last_ns: u64,
    /// Estimates since the last [`HangWatch::take_counts`].
    count: u64,
}

pub struct HangWatch {
    _node: IpcNode,
    watched: Vec<Watched>,
    hang_after_ns: u64,
    grace_ns: u64,
    /// Estimators found hung.
    pub hangs: u64,
}

impl HangWatch {
    pub fn new(rt_cfg: &Runtime, method: Method) -> Result<Self, RuntimeError> {
        let (node, _) = ports::node()?;
        let mut watched = Vec::new();
        for (child, topic, used) in [
            ("infer-ibvs", "estimate-ibvs", method.uses_ibvs()),
            ("infer-dlbvs", "estimate-dlbvs", method.uses_dlbvs()),
        ] {
            if !used {
                continue;
            }
            let service = rt_cfg.service(topic);
            let sub = ports::subscriber(
                &ports::latest_only::<EstimateMsg>(&node, &service)?,
                &service,
            )?;
            watched.push(Watched {
                child,
                service,
                sub,
                last_ns: 0,
                count: 0,
            });
        }
        let s = &rt_cfg.rt.supervisor;
        Ok(Self {
            _node: node,
            watched,
            hang_after_ns: crate::config::ms_to_ns(s.hang_after_ms),
            grace_ns: (s.startup_grace_s * 1e9) as u64,
            hangs: 0,
        })
    }

    /// Takes the estimates that arrived and names the estimators silent for too long;
    /// `started_ns(child)` is when a running child was started (None: not running).
    pub fn check(
        &mut self,
        now_ns: u64,
        started_ns: impl Fn(&str) -> Option<u64>,
    ) -> Result<Vec<&'static str>, RuntimeError> {
        let mut hung = Vec::new();
        for w in &mut self.watched {
            while ports::receive(&w.sub, &w.service)?.is_some() {
                w.last_ns = now_ns;
                w.count += 1;
            }
            let Some(started) = started_ns(w.child) else {
                continue;
            };
            if self.hang_after_ns == 0 {
                continue;
            }
            let since = w.last_ns.max(started + self.grace_ns);
            if now_ns > since && now_ns - since > self.hang_after_ns {
                tracing::warn!(
                    "run: {} published nothing for {} ms: hung; killing it",
                    w.child,
                    (now_ns - w.last_ns.max(started)) / 1_000_000
                );
                self.hangs += 1;
                w.last_ns = now_ns;
                hung.push(w.child);
            }
        }
        Ok(hung)
    }

    /// Estimates per estimator since the last call (short names: ibvs, dlbvs).
    pub fn take_counts(&mut self) -> Vec<(&'static str, u64)> {
        self.watched
            .iter_mut()
            .map(|w| {
                let n = std::mem::take(&mut w.count);
                (w.child.trim_start_matches("infer-"), n)
            })
            .collect()
    }
}
