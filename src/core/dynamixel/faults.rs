//! Faults the servo emulator injects into its replies, counted per servo so that a fault test is
//! repeatable: `KIND@ID:AFTER+COUNT` acts on `COUNT` replies of servo `ID` (`*`: every servo)
//! after its first `AFTER` replies. Kinds: `drop` (the reply is not sent), `crc` (sent with a
//! corrupt CRC), `delay` (sent late, past any timeout), `hwerror` (the servo raises an overload
//! and turns its torque off, as an XL430 under too much tendon load does), `disconnect` (a cut
//! cable: for `COUNT` instruction packets on the bus after the first `AFTER`, the servos neither
//! receive nor answer; its ID must be `*`).

use std::collections::HashMap;

/// What happens to a reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    Drop,
    Crc,
    Delay,
    HardwareError,
    Disconnect,
}

impl FaultKind {
    /// The name in a fault spec.
    pub fn name(self) -> &'static str {
        match self {
            Self::Drop => "drop",
            Self::Crc => "crc",
            Self::Delay => "delay",
            Self::HardwareError => "hwerror",
            Self::Disconnect => "disconnect",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "drop" => Self::Drop,
            "crc" => Self::Crc,
            "delay" => Self::Delay,
            "hwerror" => Self::HardwareError,
            "disconnect" => Self::Disconnect,
            _ => return None,
        })
    }
}

/// One fault of a plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fault {
    pub kind: FaultKind,
    /// The servo whose replies count (None: every servo's).
    pub id: Option<u8>,
    pub after: u32,
    pub count: u32,
}

/// A fault spec that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("fault `{spec}`: {why} (expected KIND@ID:AFTER+COUNT, KIND one of drop, crc, delay, hwerror, disconnect; ID a servo or *)")]
pub struct FaultSpecError {
    pub spec: String,
    pub why: &'static str,
}

impl std::str::FromStr for Fault {
    type Err = FaultSpecError;
    fn from_str(spec: &str) -> Result<Self, FaultSpecError> {
        let err = |why| FaultSpecError {
            spec: spec.to_string(),
            why,
        };
        let (kind, rest) = spec.split_once('@').ok_or(err("no @"))?;
        let kind = FaultKind::parse(kind).ok_or(err("unknown kind"))?;
        let (id, when) = rest.split_once(':').ok_or(err("no :"))?;
        let id = match id {
            "*" => None,
            n => Some(n.parse::<u8>().map_err(|_| err("bad servo ID"))?),
        };
        let (after, count) = when.split_once('+').unwrap_or((when, "1"));
        if kind == FaultKind::Disconnect && id.is_some() {
            return Err(err("a disconnect cuts the whole bus: its ID is *"));
        }
        Ok(Self {
            kind,
            id,
            after: after.parse().map_err(|_| err("bad AFTER"))?,
            count: count.parse().map_err(|_| err("bad COUNT"))?,
        })
    }
}

/// The faults of one emulator run and the replies counted so far.
#[derive(Debug, Clone, Default)]
pub struct FaultPlan {
    faults: Vec<Fault>,
    replies: HashMap<u8, u32>,
    total: u32,
    packets: u32,
    /// Faults injected so far, by kind (for the emulator's report).
    pub injected: HashMap<&'static str, u32>,
}

impl FaultPlan {
    pub fn new(faults: Vec<Fault>) -> Self {
        Self {
            faults,
            ..Self::default()
        }
    }

    /// Counts the next instruction packet on the bus; true while the bus is disconnected (the
    /// packet reaches no servo).
    pub fn on_packet(&mut self) -> bool {
        let n = self.packets;
        self.packets += 1;
        let cut = self.faults.iter().any(|f| {
            f.kind == FaultKind::Disconnect && n >= f.after && n < f.after.saturating_add(f.count)
        });
        if cut {
            *self
                .injected
                .entry(FaultKind::Disconnect.name())
                .or_insert(0) += 1;
        }
        cut
    }

    /// Counts the next reply of servo `id` and says what to do with it (None: send it as it is).
    pub fn on_reply(&mut self, id: u8) -> Option<FaultKind> {
        let n = self.replies.entry(id).or_insert(0);
        let (own, all) = (*n, self.total);
        *n += 1;
        self.total += 1;
        let hit = self.faults.iter().find(|f| {
            if f.kind == FaultKind::Disconnect {
                return false;
            }
            let k = if f.id.is_some() { own } else { all };
            f.id.is_none_or(|i| i == id) && k >= f.after && k < f.after.saturating_add(f.count)
        })?;
        let name = hit.kind.name();
        *self.injected.entry(name).or_insert(0) += 1;
        Some(hit.kind)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_faults_hit_the_counted_replies() {
        let f: Fault = "drop@2:3+2".parse().unwrap();
        assert_eq!(
            f,
            Fault {
                kind: FaultKind::Drop,
                id: Some(2),
                after: 3,
                count: 2
            }
        );
        assert!("boom@2:1".parse::<Fault>().is_err());
        assert!("drop@x:1"
            .parse::<Fault>()
            .unwrap_err()
            .to_string()
            .contains("bad servo ID"));
        let mut plan = FaultPlan::new(vec![f, "crc@*:10".parse().unwrap()]);
        let got: Vec<Option<FaultKind>> = (0..6).map(|_| plan.on_reply(2)).collect();
        assert_eq!(
            got,
            [
                None,
                None,
                None,
                Some(FaultKind::Drop),
                Some(FaultKind::Drop),
                None
            ]
        );
        for _ in 0..4 {
            assert_eq!(plan.on_reply(1), None);
        }
        assert_eq!(
            plan.on_reply(3),
            Some(FaultKind::Crc),
            "the 11th reply on the bus"
        );
        assert_eq!(plan.on_reply(3), None);
        assert_eq!(plan.injected["drop"], 2);
    }

    #[test]
    fn a_disconnect_cuts_the_counted_packets_of_the_whole_bus() {
        assert!("disconnect@2:1+1".parse::<Fault>().is_err());
        let mut plan = FaultPlan::new(vec!["disconnect@*:2+3".parse().unwrap()]);
        let cut: Vec<bool> = (0..7).map(|_| plan.on_packet()).collect();
        assert_eq!(cut, [false, false, true, true, true, false, false]);
        assert_eq!(
            plan.on_reply(1),
            None,
            "replies are not what a disconnect counts"
        );
    }
}
