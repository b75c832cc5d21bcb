//! Trust (ipc-schemas/README.md): which publishers a subscriber accepts frames from.
//!
//! The boundary is the Unix user, and each signal may be pinned to the iceoryx2 node names
//! allowed to publish it (`--trust SIGNAL=NODE`, `*` for every signal): robot state and the
//! authorised instruction come from their own processes, never from the VLA's report about
//! itself. Every sample names its publisher (iceoryx2's id, not a header field the publisher
//! writes). A [`Gate`] per subscriber remembers the verdict on each publisher it has seen in a
//! fixed array, so the per-sample check is a compare and never allocates; the first sample
//! of a new publisher takes the slow path, [`identify`], which looks its node's name and its
//! process's user up (iceoryx2's node list, `/proc`), and [`Trust::judge`] decides.

use std::os::unix::fs::MetadataExt;
use std::str::FromStr;

use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use ipc_schemas::Signal;

use crate::ipc::tap::AnySubscriber;

/// One `SIGNAL=NODE` rule: `signal` (None: every signal) may come from the node named `node`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrustRule {
    pub signal: Option<Signal>,
    pub node: String,
}

/// Why a `--trust` rule does not parse.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum TrustRuleError {
    #[error("`{0}` is not SIGNAL=NODE (SIGNAL a signal name or *)")]
    Syntax(String),
    #[error("`{0}` is not a signal name")]
    Signal(String),
}

impl FromStr for TrustRule {
    type Err = TrustRuleError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let Some((signal, node)) = s.split_once('=') else {
            return Err(TrustRuleError::Syntax(s.to_string()));
        };
        let (signal, node) = (signal.trim(), node.trim());
        if node.is_empty() {
            return Err(TrustRuleError::Syntax(s.to_string()));
        }
        let signal = match signal {
            "*" => None,
            name => Some(
                Signal::ALL
                    .iter()
                    .copied()
                    .find(|x| x.as_str() == name)
                    .ok_or_else(|| TrustRuleError::Signal(name.to_string()))?,
            ),
        };
        Ok(TrustRule {
            signal,
            node: node.to_string(),
        })
    }
}

/// A publisher as far as trust needs it.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct PublisherInfo {
    /// iceoryx2's publisher id (printed as 32 hex digits: JSON numbers do not hold a u128).
    #[serde(serialize_with = "hex_id")]
    pub id: u128,
    /// Its node's name, if the node is alive and readable.
    pub node: Option<String>,
    pub pid: Option<i32>,
    /// The user its process runs as (None when its pid is not visible here, e.g. another
    /// PID namespace).
    pub uid: Option<u32>,
}

fn hex_id<S: serde::Serializer>(id: &u128, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(&format_args!("{id:032x}"))
}

/// Why a publisher is refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum Untrusted {
    #[error("its process runs as uid {uid}, not as this user ({own})")]
    OtherUser { uid: u32, own: u32 },
    #[error("its node {name:?} is not trusted for {signal} (trusted: {allowed})")]
    Node {
        name: String,
        signal: &'static str,
        allowed: String,
    },
    #[error("its node cannot be identified (gone, or not readable)")]
    Unknown,
}

/// The trust policy: the user every publisher must run as, and the node rules.
#[derive(Clone, Debug)]
pub struct Trust {
    pub rules: Vec<TrustRule>,
    pub uid: u32,
}

impl Trust {
    /// The policy for this process's user.
    pub fn new(rules: Vec<TrustRule>) -> Trust {
        let uid = std::fs::metadata("/proc/self").map_or(u32::MAX, |m| m.uid());
        Trust { rules, uid }
    }

    /// Whether `p` may publish `signal`: its process runs as this user (when visible), and its
    /// node is one the signal's rules name (the `*` rules for a signal without its own; any
    /// node without rules).
    pub fn judge(&self, signal: Signal, p: &PublisherInfo) -> Result<(), Untrusted> {
        if let Some(uid) = p.uid.filter(|&u| u != self.uid) {
            return Err(Untrusted::OtherUser { uid, own: self.uid });
        }
        // The signal's own rules, else the `*` rules, else any node.
        let own = |r: &&TrustRule| r.signal == Some(signal);
        let names: Vec<&str> = if self.rules.iter().any(|r| own(&r)) {
            self.rules
                .iter()
                .filter(own)
                .map(|r| r.node.as_str())
                .collect()
        } else {
            self.rules
                .iter()
                .filter(|r| r.signal.is_none())
                .map(|r| r.node.as_str())
                .collect()
        };
        if names.is_empty() {
            return Ok(());
        }
        let Some(name) = &p.node else {
            return Err(Untrusted::Unknown);
        };
        if names.contains(&name.as_str()) {
            Ok(())
        } else {
            Err(Untrusted::Node {
                name: name.clone(),
                signal: signal.as_str(),
                allowed: names.join(", "),
            })
        }
    }
}

/// Looks up the publisher `id` of `sub`'s service: its node's name and its process's user.
/// None when the publisher is gone. Allocates: call it once per new publisher.
pub fn identify(config: &Config, sub: &dyn AnySubscriber, id: u128) -> Option<PublisherInfo> {
    let mut node_id: Option<UniqueNodeId> = None;
    sub.publishers(&mut |p, n| {
        if p == id {
            node_id = Some(*n);
        }
    });
    let node_id = node_id?;
    let pid = node_id.pid::<ipc::Service>().ok().map(|p| p.value());
    let mut node = None;
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Alive(v) = &state {
            if *v.id() == node_id {
                node = v.details().as_ref().map(|d| d.name().to_string());
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    });
    let uid = pid.and_then(|p| {
        std::fs::metadata(format!("/proc/{p}"))
            .ok()
            .map(|m| m.uid())
    });
    Some(PublisherInfo { id, node, pid, uid })
}

/// Publishers remembered per subscriber; a further new one evicts the oldest verdict (it is
/// judged again if it sends again).
const REMEMBERED: usize = 8;

/// A subscriber's verdicts on the publishers it has seen. Fixed-size: checking never
/// allocates.
#[derive(Clone, Copy, Debug, Default)]
pub struct Gate {
    seen: [(u128, bool); REMEMBERED],
    len: usize,
    next: usize,
}

impl Gate {
    /// The verdict on publisher `id`, if it was judged.
    pub fn check(&self, id: u128) -> Option<bool> {
        self.seen[..self.len]
            .iter()
            .find(|s| s.0 == id)
            .map(|s| s.1)
    }

    /// Remembers the verdict on `id`.
    pub fn learn(&mut self, id: u128, trusted: bool) {
        if self.len < REMEMBERED {
            self.seen[self.len] = (id, trusted);
            self.len += 1;
        } else {
            self.seen[self.next] = (id, trusted);
            self.next = (self.next + 1) % REMEMBERED;
        }
    }
}

/// Told about each new publisher and the verdict on it (to log it).
pub type OnNew<'a> = dyn FnMut(Option<&PublisherInfo>, &Result<(), Untrusted>) + 'a;

impl Gate {
    /// Whether a sample of `signal` from publisher `id` on `sub` is accepted. A publisher not
    /// seen before is identified and judged once; `on_new` is told (to log it).
    pub fn admit(
        &mut self,
        id: u128,
        signal: Signal,
        (trust, config): (&Trust, &Config),
        sub: &dyn AnySubscriber,
        on_new: &mut OnNew<'_>,
    ) -> bool {
        if let Some(v) = self.check(id) {
            return v;
        }
        let info = identify(config, sub, id);
        let verdict = info
            .as_ref()
            .map_or(Err(Untrusted::Unknown), |p| trust.judge(signal, p));
        on_new(info.as_ref(), &verdict);
        self.learn(id, verdict.is_ok());
        verdict.is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn publisher(node: Option<&str>, uid: Option<u32>) -> PublisherInfo {
        PublisherInfo {
            id: 1,
            node: node.map(str::to_string),
            pid: Some(10),
            uid,
        }
    }

    #[test]
    fn rules_parse_and_refuse_what_they_do_not_name() {
        assert_eq!(
            "action=vla".parse(),
            Ok(TrustRule {
                signal: Some(Signal::Action),
                node: "vla".into()
            })
        );
        assert_eq!(
            "*= ctl ".parse::<TrustRule>().map(|r| (r.signal, r.node)),
            Ok((None, "ctl".into()))
        );
        assert!(matches!(
            "actions=vla".parse::<TrustRule>(),
            Err(TrustRuleError::Signal(_))
        ));
        assert!(matches!(
            "action".parse::<TrustRule>(),
            Err(TrustRuleError::Syntax(_))
        ));
        assert!(matches!(
            "action=".parse::<TrustRule>(),
            Err(TrustRuleError::Syntax(_))
        ));
    }

    #[test]
    fn the_user_is_the_boundary_and_rules_pin_signals_to_nodes() {
        let open = Trust {
            rules: vec![],
            uid: 1000,
        };
        assert_eq!(
            open.judge(Signal::Action, &publisher(Some("x"), Some(1000))),
            Ok(())
        );
        assert_eq!(
            open.judge(Signal::Action, &publisher(None, None)),
            Ok(()),
            "no rules: any node of this user (or of an unseen pid)"
        );
        assert_eq!(
            open.judge(Signal::Action, &publisher(Some("x"), Some(0))),
            Err(Untrusted::OtherUser { uid: 0, own: 1000 })
        );
        let pinned = Trust {
            rules: vec![
                "robot_state=ctl".parse().expect("rule"),
                "*=vla".parse().expect("rule"),
            ],
            uid: 1000,
        };
        let vla = publisher(Some("vla"), Some(1000));
        let ctl = publisher(Some("ctl"), Some(1000));
        assert_eq!(pinned.judge(Signal::Action, &vla), Ok(()));
        assert!(matches!(
            pinned.judge(Signal::Action, &ctl),
            Err(Untrusted::Node { .. })
        ));
        assert_eq!(pinned.judge(Signal::RobotState, &ctl), Ok(()));
        // A signal's own rules replace `*` for it: the VLA cannot report the robot's state.
        assert!(matches!(
            pinned.judge(Signal::RobotState, &vla),
            Err(Untrusted::Node { .. })
        ));
        assert_eq!(
            pinned.judge(Signal::Action, &publisher(None, Some(1000))),
            Err(Untrusted::Unknown)
        );
    }

    #[test]
    fn a_publisher_prints_as_json() {
        let p = PublisherInfo {
            id: u128::MAX,
            ..publisher(Some("vla"), Some(1))
        };
        let v = serde_json::to_value(&p).expect("json");
        assert_eq!(v["id"], "f".repeat(32));
        assert_eq!(v["node"], "vla");
    }

    #[test]
    fn the_gate_remembers_verdicts_in_fixed_space() {
        let mut g = Gate::default();
        assert_eq!(g.check(5), None);
        g.learn(5, false);
        g.learn(6, true);
        assert_eq!((g.check(5), g.check(6)), (Some(false), Some(true)));
        for id in 100..100 + REMEMBERED as u128 {
            g.learn(id, true);
        }
        assert_eq!(g.check(5), None, "the oldest verdict made room");
        assert_eq!(g.check(100 + REMEMBERED as u128 - 1), Some(true));
    }
}
