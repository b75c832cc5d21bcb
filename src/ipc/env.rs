//! Where iceoryx2 keeps its files, and how vigil's processes create their node.
//!
//! [`IpcEnv`] is read from `VIGIL_IOX2_*` environment variables (so tests and several vigil
//! deployments are isolated from each other and from a user's other iceoryx2 applications) and
//! turned into an iceoryx2 [`Config`]. [`create_node`] builds a node that turns SIGINT/SIGTERM
//! into termination requests, then removes the stale resources of dead nodes and logs what it
//! removed (iceoryx2's own clean-up at creation is silent, so it is switched off).

use iceoryx2::prelude::*;

use crate::diag::Level;

/// Environment variable: iceoryx2 file-name prefix for every file vigil creates.
pub const ENV_PREFIX: &str = "VIGIL_IOX2_PREFIX";
/// Environment variable: iceoryx2 root directory for node and service files.
pub const ENV_ROOT: &str = "VIGIL_IOX2_ROOT";
/// Environment variable: an iceoryx2 TOML config file to start from.
pub const ENV_CONFIG: &str = "VIGIL_IOX2_CONFIG";

/// Where iceoryx2 keeps its files.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct IpcEnv {
    /// iceoryx2 config file to start from; iceoryx2's defaults when `None`.
    pub config_file: Option<String>,
    /// File-name prefix (`[global] prefix`); iceoryx2's `iox2_` when `None`.
    pub prefix: Option<String>,
    /// Root path (`[global] root-path`); iceoryx2's `/tmp/iceoryx2/` when `None`.
    pub root: Option<String>,
}

/// Errors turning an [`IpcEnv`] into an iceoryx2 config.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("invalid iceoryx2 {what} {value:?}")]
    Name {
        what: &'static str,
        value: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("cannot load the iceoryx2 config file {path:?}")]
    File {
        path: String,
        #[source]
        source: iceoryx2::config::ConfigCreationError,
    },
}

/// Errors creating a node.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("invalid node name {name:?}")]
    Name {
        name: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("cannot create the iceoryx2 node {name:?}")]
    Create {
        name: String,
        #[source]
        source: iceoryx2::node::NodeCreationFailure,
    },
}

impl IpcEnv {
    /// Reads [`ENV_CONFIG`], [`ENV_PREFIX`] and [`ENV_ROOT`].
    pub fn from_env() -> Self {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        IpcEnv {
            config_file: var(ENV_CONFIG),
            prefix: var(ENV_PREFIX),
            root: var(ENV_ROOT),
        }
    }

    /// The iceoryx2 configuration these settings describe.
    pub fn config(&self) -> Result<Config, ConfigError> {
        let name = |what, value: &str| {
            let value = value.to_string();
            move |source| ConfigError::Name {
                what,
                value,
                source,
            }
        };
        let mut config = match &self.config_file {
            Some(path) => {
                let file = FilePath::new(path.as_bytes()).map_err(name("config path", path))?;
                Config::from_file(&file).map_err(|source| ConfigError::File {
                    path: path.clone(),
                    source,
                })?
            }
            None => Config::default(),
        };
        if let Some(prefix) = &self.prefix {
            config.global.prefix =
                FileName::new(prefix.as_bytes()).map_err(name("prefix", prefix))?;
        }
        if let Some(root) = &self.root {
            let mut dir = root.clone();
            if !dir.ends_with('/') {
                dir.push('/');
            }
            let path = Path::new(dir.as_bytes()).map_err(name("root path", root))?;
            config.global.set_root_path(&path);
        }
        // vigil removes dead nodes itself right after creating its node, so it can report
        // what it removed (iceoryx2's own clean-up at creation is silent).
        config.global.node.cleanup_dead_nodes_on_creation = false;
        Ok(config)
    }
}

/// A node and what its start-up cleaned.
pub struct NodeHandle {
    pub node: Node<ipc::Service>,
    /// Dead nodes whose stale resources were removed at start-up.
    pub cleaned_dead_nodes: u64,
    /// Dead nodes that could not be cleaned (e.g. another user's).
    pub failed_cleanups: u64,
}

/// Creates a node named `name` that turns SIGINT/SIGTERM into termination requests, removes
/// stale resources of dead nodes, and logs how many it removed or could not remove.
pub fn create_node(name: &str, env: &IpcEnv) -> Result<NodeHandle, NodeError> {
    let config = env.config()?;
    let node_name = NodeName::new(name).map_err(|source| NodeError::Name {
        name: name.to_string(),
        source,
    })?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|source| NodeError::Create {
            name: name.to_string(),
            source,
        })?;
    // Until a handler is installed a SIGTERM kills the process with the default action:
    // install vigil's now, before the caller announces it is ready, so a supervisor's stop is
    // always a clean termination request (`shutdown`, which also survives a SIGCONT).
    if let Err(e) = super::shutdown::install() {
        crate::diag!(Level::Warn, name, "{e}");
    }
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 {
        crate::diag!(
            Level::Info,
            name,
            "removed the stale resources of {} dead node(s)",
            state.cleanups
        );
    }
    if state.failed_cleanups > 0 {
        crate::diag!(
            Level::Warn,
            name,
            "could not remove the resources of {} dead node(s) (another user's?)",
            state.failed_cleanups
        );
    }
    Ok(NodeHandle {
        node,
        cleaned_dead_nodes: state.cleanups,
        failed_cleanups: state.failed_cleanups,
    })
}
