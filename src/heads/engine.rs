//! The graph behind a [`super::Head`], on the process's backend: tract called directly
//! ([`super::tract`]), or ONNX Runtime through `ort`'s API table ([`super::ffi`]).
//!
//! Either way the engine owns the head's input tensors — the features, then a streaming head's
//! state — which the head writes in place; [`Engine::run`] runs the graph on them, copies the
//! first output into the head's buffer and each state output into the state input it feeds.

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{Tensor, ValueType};

use super::backend::{self, Backend};
use super::ffi;
use super::tract::{self, Port, TractGraph};

pub(super) enum Engine {
    Tract(TractGraph),
    Ort {
        session: Session,
        /// The graph's input and output names, as the C API takes them.
        names: ffi::Names,
        inputs: Vec<Tensor<f32>>,
    },
}

/// Why an engine could not be made: loading the graph, or a port the head cannot use.
#[derive(Debug)]
pub(super) enum LoadError {
    Session(String),
    Interface(String),
}

impl Engine {
    /// Loads `bytes` on `backend` (set up by [`backend::init`]) and returns the engine with the
    /// graph's inputs and outputs, for the manifest to check before any call.
    pub(super) fn load(
        backend: &Backend,
        bytes: &[u8],
    ) -> Result<(Engine, Vec<Port>, Vec<Port>), LoadError> {
        match backend {
            Backend::Tract => {
                let (graph, ins, outs) = TractGraph::load(bytes)?;
                Ok((Engine::Tract(graph), ins, outs))
            }
            Backend::OnnxRuntime(_) => Self::load_ort(bytes),
        }
    }

    fn load_ort(bytes: &[u8]) -> Result<(Engine, Vec<Port>, Vec<Port>), LoadError> {
        let session_error = |e: ort::Error| LoadError::Session(e.to_string());
        let env = backend::environment()
            .ok_or_else(|| LoadError::Session("ONNX Runtime is not set up".into()))?;
        // One thread inside each node: the heads are small, and the VLA owns the other cores.
        let session = Session::builder(env)
            .and_then(|b| Ok(b.with_optimization_level(GraphOptimizationLevel::Level3)?))
            .and_then(|b| Ok(b.with_intra_threads(1)?))
            .and_then(|mut b| b.commit_from_memory(bytes))
            .map_err(session_error)?;
        let ports = |outlets: &[ort::value::Outlet]| -> Vec<Port> {
            outlets
                .iter()
                .map(|o| {
                    let shape = match o.dtype() {
                        ValueType::Tensor { shape, .. } => shape.to_vec(),
                        _ => Vec::new(),
                    };
                    (o.name().to_string(), shape)
                })
                .collect()
        };
        let (ins, outs) = (ports(session.inputs()), ports(session.outputs()));
        let mut inputs = Vec::with_capacity(ins.len());
        for port in &ins {
            let dims = fixed_dims(port)?;
            let n = dims.iter().product();
            inputs.push(Tensor::from_array((dims, vec![0.0f32; n])).map_err(session_error)?);
        }
        let names = ffi::Names::new(&port_names(&ins), &port_names(&outs)).ok_or_else(|| {
            LoadError::Interface(format!(
                "a head has at most {} inputs and outputs, with names free of NUL bytes",
                ffi::MAX_PORTS
            ))
        })?;
        let engine = Engine::Ort {
            session,
            names,
            inputs,
        };
        Ok((engine, ins, outs))
    }

    pub(super) fn input_count(&self) -> usize {
        match self {
            Engine::Tract(g) => g.input_count(),
            Engine::Ort { inputs, .. } => inputs.len(),
        }
    }

    pub(super) fn input(&self, i: usize) -> &[f32] {
        match self {
            Engine::Tract(g) => g.input(i),
            Engine::Ort { inputs, .. } => inputs[i].extract_tensor().1,
        }
    }

    pub(super) fn input_mut(&mut self, i: usize) -> &mut [f32] {
        match self {
            Engine::Tract(g) => g.input_mut(i),
            Engine::Ort { inputs, .. } => inputs[i].extract_tensor_mut().1,
        }
    }

    /// Runs the graph on the inputs as they are; writes the first output into `out` and output
    /// `state_from[k]` into input `1 + k`. On an error the inputs may hold part of a new state:
    /// the caller restores what it needs.
    pub(super) fn run(&mut self, out: &mut [f32], state_from: &[usize]) -> Result<(), String> {
        match self {
            Engine::Tract(g) => {
                let outputs = g.run()?;
                copy(out, tract::f32s(&outputs, 0)?, "output")?;
                for (k, &from) in state_from.iter().enumerate() {
                    copy(
                        g.input_mut(1 + k),
                        tract::f32s(&outputs, from)?,
                        "state output",
                    )?;
                }
            }
            Engine::Ort {
                session,
                names,
                inputs,
            } => {
                // Not `Session::run`, which leaks per output (`ffi`).
                let outputs = ffi::run(session, names, inputs)?;
                copy(out, outputs.f32s(0)?, "output")?;
                for (k, &from) in state_from.iter().enumerate() {
                    copy(
                        inputs[1 + k].extract_tensor_mut().1,
                        outputs.f32s(from)?,
                        "state output",
                    )?;
                }
            }
        }
        Ok(())
    }
}

/// A graph input's dimensions, refused when one is not fixed.
pub(super) fn fixed_dims((name, shape): &Port) -> Result<Vec<usize>, LoadError> {
    shape
        .iter()
        .map(|&d| usize::try_from(d))
        .collect::<Result<_, _>>()
        .map_err(|_| {
            LoadError::Interface(format!(
                "input {name:?} has the dynamic shape {shape:?}: heads take fixed shapes"
            ))
        })
}

fn port_names(ports: &[Port]) -> Vec<&str> {
    ports.iter().map(|(n, _)| n.as_str()).collect()
}

/// A backend that returns another size than the graph declares is an error, not a panic.
fn copy(dst: &mut [f32], src: &[f32], what: &str) -> Result<(), String> {
    if dst.len() != src.len() {
        return Err(format!(
            "{what} of {} values, expected {}",
            src.len(),
            dst.len()
        ));
    }
    dst.copy_from_slice(src);
    Ok(())
}
