//! What `vigil inspect` sees: the contract's services that exist under an iceoryx2 config, and a
//! tally of the frames received on each.
//!
//! [`discover`] lists iceoryx2's publish-subscribe services, keeps those whose names parse as
//! contract names (`<prefix>/<robot>/<source>/<signal>[/<layer>]`), and says whether each was
//! created with the header type the contract expects. A [`Tally`] per service counts frames,
//! their rate and payload sizes, keeps the last header, and counts rejections by reason after
//! validating every frame as a receiver would (without a model to compare `model_id` with).

use std::collections::BTreeMap;

use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;
use ipc_schemas::service::parse_service_name;
use ipc_schemas::validate::validate_raw;
use ipc_schemas::{Expect, Limits, Signal, Source};

/// One contract service found under the config.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServiceInfo {
    pub name: String,
    pub robot: String,
    pub signal: Signal,
    pub source: Option<Source>,
    pub layer: Option<u32>,
    /// The user-header type name the service was created with.
    pub header_type: String,
    /// Whether that is the contract's header type for the signal.
    pub compatible: bool,
    /// Nodes attached to the service.
    pub nodes: usize,
}

/// Why services could not be listed.
#[derive(Debug, thiserror::Error)]
#[error("cannot list iceoryx2 services: {0}")]
pub struct DiscoverError(String);

/// The contract services under `config` whose prefix is `prefix` (and robot `robot`, if given).
pub fn discover(
    config: &Config,
    prefix: &str,
    robot: Option<&str>,
) -> Result<Vec<ServiceInfo>, DiscoverError> {
    let mut found = Vec::new();
    ipc::Service::list(config, |details| {
        let s = &details.static_details;
        let StaticPattern::PublishSubscribe(ps) = s.messaging_pattern() else {
            return CallbackProgression::Continue;
        };
        let name = s.name().to_string();
        let Some(parts) = parse_service_name(&name) else {
            return CallbackProgression::Continue;
        };
        if parts.prefix != prefix || robot.is_some_and(|r| r != parts.robot) {
            return CallbackProgression::Continue;
        }
        let header_type = ps
            .message_type_details()
            .user_header
            .type_name()
            .to_string();
        found.push(ServiceInfo {
            robot: parts.robot.to_string(),
            signal: parts.signal,
            source: parts.source,
            layer: parts.layer,
            compatible: header_type == parts.signal.header_type_name(),
            header_type,
            nodes: details
                .dynamic_details
                .as_ref()
                .map_or(0, |d| d.nodes.len()),
            name,
        });
        CallbackProgression::Continue
    })
    .map_err(|e| DiscoverError(format!("{e:?}")))?;
    found.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(found)
}

/// One iceoryx2 node and its state.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct NodeRow {
    /// `alive`, `dead` (its process died; the next vigil start-up cleans it), `inaccessible`
    /// (another user's) or `undefined`.
    pub state: &'static str,
    pub id: String,
    pub name: Option<String>,
}

/// Every node under `config`.
pub fn nodes(config: &Config) -> Result<Vec<NodeRow>, DiscoverError> {
    use iceoryx2::node::NodeView;
    let mut rows = Vec::new();
    Node::<ipc::Service>::list(config, |state| {
        let (kind, id, details) = match &state {
            NodeState::Alive(v) => ("alive", format!("{:?}", v.id()), v.details().clone()),
            NodeState::Dead(v) => ("dead", format!("{:?}", v.id()), v.details().clone()),
            NodeState::Inaccessible(id) => ("inaccessible", format!("{id:?}"), None),
            NodeState::Undefined(id) => ("undefined", format!("{id:?}"), None),
        };
        rows.push(NodeRow {
            state: kind,
            id,
            name: details.map(|d| d.name().to_string()),
        });
        CallbackProgression::Continue
    })
    .map_err(|e| DiscoverError(format!("{e:?}")))?;
    Ok(rows)
}

/// Frames seen on one service.
#[derive(Clone, Debug, Default)]
pub struct Tally {
    pub frames: u64,
    pub rejected: BTreeMap<&'static str, u64>,
    pub payload_last: usize,
    pub payload_total: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    pub last_header: Vec<u8>,
}

impl Tally {
    /// Counts one frame received at `now_ns`, validating it as a receiver of `signal` from
    /// `source` would.
    pub fn add(
        &mut self,
        signal: Signal,
        source: Option<Source>,
        header: &[u8],
        payload: &[u8],
        now_ns: u64,
    ) {
        self.frames += 1;
        self.payload_last = payload.len();
        self.payload_total += payload.len() as u64;
        self.first_ns.get_or_insert(now_ns);
        self.last_ns = Some(now_ns);
        self.last_header.clear();
        self.last_header.extend_from_slice(header);
        let expect = Expect {
            source,
            model_id: None,
        };
        if let Err(e) = validate_raw(signal, header, payload, &Limits::default(), &expect) {
            *self.rejected.entry(e.kind()).or_default() += 1;
        }
    }

    /// Frames per second between the first and the last frame (from three frames on: two
    /// frames may be a kept history sample and its successor, microseconds apart).
    pub fn rate_hz(&self) -> Option<f64> {
        match (self.first_ns, self.last_ns) {
            (Some(a), Some(b)) if b > a && self.frames > 2 => {
                Some((self.frames - 1) as f64 * 1e9 / (b - a) as f64)
            }
            _ => None,
        }
    }

    pub fn payload_mean(&self) -> Option<f64> {
        (self.frames > 0).then(|| self.payload_total as f64 / self.frames as f64)
    }
}
