//! Discovery: the contract's services and the nodes that exist under an iceoryx2 config.
//!
//! [`discover`] lists iceoryx2's publish-subscribe services, keeps those whose names parse as
//! contract names (`<prefix>/<robot>/<source>/<signal>[/<layer>]`), and says whether each was
//! created with the header type the contract expects; [`nodes`] lists every node with its
//! state (alive, dead, another user's). `vigil inspect`, `vigil record` and `vigil ipc nodes`
//! build on them. Listing parses every service's static config (TOML, milliseconds per call);
//! [`service_files`] reads only the names in iceoryx2's service directory, so a watcher can list
//! again only when that set changed.

use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;
use ipc_schemas::service::parse_service_name;
use ipc_schemas::{Signal, Source};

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

/// Why services or nodes could not be listed.
#[derive(Debug, thiserror::Error)]
pub enum DiscoverError {
    #[error("cannot list iceoryx2 services")]
    Services(#[from] iceoryx2::service::ServiceListError),
    #[error("cannot list iceoryx2 nodes")]
    Nodes(#[from] iceoryx2::node::NodeListFailure),
}

/// The static-config files of every service under `config` (iceoryx2's service directory,
/// names with the config's prefix and static suffix), sorted; `None` when the directory cannot
/// be read. A new or removed service changes this set; the files' contents are not read.
pub fn service_files(config: &Config) -> Option<Vec<std::ffi::OsString>> {
    let g = &config.global;
    let dir = std::path::PathBuf::from(g.service_dir().to_string());
    let prefix = g.prefix.to_string();
    let suffix = g.service.static_config_storage_suffix.to_string();
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.file_name()))
        .filter(|n| {
            n.to_str()
                .is_some_and(|n| n.starts_with(&prefix) && n.ends_with(&suffix))
        })
        .collect();
    names.sort();
    Some(names)
}

/// The contract services under `config` whose prefix is `prefix` (and robot `robot`, if given).
pub fn discover(
    config: &Config,
    prefix: &str,
    robot: Option<&str>,
) -> Result<Vec<ServiceInfo>, DiscoverError> {
    discover_counted(config, prefix, robot).map(|(found, _)| found)
}

/// [`discover`], and how many services of any kind the listing saw (to compare with
/// [`service_files`]: fewer means one was still being created).
pub fn discover_counted(
    config: &Config,
    prefix: &str,
    robot: Option<&str>,
) -> Result<(Vec<ServiceInfo>, usize), DiscoverError> {
    let mut found = Vec::new();
    let mut seen = 0;
    ipc::Service::list(config, |details| {
        seen += 1;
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
    })?;
    found.sort_by(|a, b| a.name.cmp(&b.name));
    Ok((found, seen))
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
    })?;
    Ok(rows)
}

/// Removes the resources of every dead node under `config` (a SIGKILLed process leaves its
/// ports connected); returns how many were cleaned. The listeners of the services their
/// publishers fed then receive the notifier-dead event, which is how a subscriber learns
/// that its publisher died.
pub fn reap_dead_nodes(config: &Config) -> Result<usize, DiscoverError> {
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(v) = state {
            dead.push(v);
        }
        CallbackProgression::Continue
    })?;
    let n = dead.len();
    for v in dead {
        // Another process may be cleaning the same node; either way it goes.
        let _ = v.try_remove_stale_resources();
    }
    Ok(n)
}
