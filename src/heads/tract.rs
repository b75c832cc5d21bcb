//! A head's graph on tract, called directly rather than through `ort`'s API table: one optimised
//! plan and one [`TypedSimpleState`] per head, made at load and kept for the process's life.
//!
//! Why not `ort-tract`: its `Session::run` spawns a fresh plan state on every call (the ops'
//! states, the value table, the packing scratch), clones every input tensor, and converts names
//! and outputs through heap strings — 48–75 allocations per call of an openvla head, 17–25 here
//! (perf/README.md; the sidecar's CPU in the 50 Hz system moved by less than its run-to-run
//! spread). Here the inputs are tensors the head owns behind an `Arc`: a call hands
//! the plan a second reference to each (no copy), the state drops it when the turn ends, and the
//! head writes the next step's features and state in place. The outputs are the plan's own
//! tensors, read where they lie and dropped.

use std::sync::Arc;

use super::engine::{fixed_dims, LoadError};

use tract_onnx::prelude::{
    DatumType, Framework, InferenceModelExt, IntoRunnable, OutletId, TValue, TVec, Tensor,
    TypedModel, TypedSimpleState,
};

/// A port of the graph as the manifest names it: its name and shape (-1 where not fixed).
pub(super) type Port = (String, Vec<i64>);

pub(super) struct TractGraph {
    state: TypedSimpleState,
    inputs: Vec<Arc<Tensor>>,
}

impl TractGraph {
    /// Parses and optimises the ONNX bytes and makes the head's one plan state; returns the graph
    /// with its inputs and outputs for the manifest to check. Inputs are zeros of their shapes.
    pub(super) fn load(bytes: &[u8]) -> Result<(TractGraph, Vec<Port>, Vec<Port>), LoadError> {
        let err = |e: tract_onnx::prelude::TractError| LoadError::Session(format!("{e:#}"));
        // Optimised: tract otherwise interprets the plain typed graph, ~80× slower and thousands
        // of allocations per call on these heads (measured, perf/README.md).
        let model: TypedModel = tract_onnx::onnx()
            .model_for_read(&mut &bytes[..])
            .and_then(|m| m.into_optimized())
            .map_err(err)?;
        let port = |o: &OutletId, name: String| -> Result<Port, LoadError> {
            let fact = model.outlet_fact(*o).map_err(err)?;
            let shape = fact
                .shape
                .iter()
                .map(|d| d.to_i64().unwrap_or(-1))
                .collect();
            Ok((name, shape))
        };
        let ins: Vec<Port> = model
            .input_outlets()
            .map_err(err)?
            .iter()
            .map(|o| port(o, model.node(o.node).name.clone()))
            .collect::<Result<_, _>>()?;
        let outs: Vec<Port> = model
            .output_outlets()
            .map_err(err)?
            .iter()
            .map(|o| {
                let name = model.outlet_label(*o).map(str::to_owned);
                port(o, name.unwrap_or_else(|| model.node(o.node).name.clone()))
            })
            .collect::<Result<_, _>>()?;
        let mut inputs = Vec::with_capacity(ins.len());
        for (i, port) in ins.iter().enumerate() {
            let dims = fixed_dims(port)?;
            let dt = model.input_fact(i).map_err(err)?.datum_type;
            if dt != DatumType::F32 {
                return Err(LoadError::Interface(format!(
                    "input {:?} is {dt:?}: heads take float32",
                    port.0
                )));
            }
            let mut t = Tensor::zero::<f32>(&dims).map_err(err)?;
            // Checked once here, so that `input_mut` cannot fail later: tract aligns a tensor's
            // storage to its vector size, and a clone keeps its alignment.
            bytemuck::try_cast_slice_mut::<u8, f32>(t.as_bytes_mut())
                .map_err(|e| LoadError::Session(format!("input {:?}: {e}", port.0)))?;
            inputs.push(Arc::new(t));
        }
        let plan = model.into_runnable().map_err(err)?;
        let state = TypedSimpleState::new(&plan).map_err(err)?;
        Ok((TractGraph { state, inputs }, ins, outs))
    }

    pub(super) fn input_count(&self) -> usize {
        self.inputs.len()
    }

    pub(super) fn input(&self, i: usize) -> &[f32] {
        bytemuck::cast_slice(self.inputs[i].as_bytes())
    }

    /// The input's values to write; in place, since the plan holds no reference to them between
    /// calls (if it ever did, this copies the tensor first rather than change what it holds).
    pub(super) fn input_mut(&mut self, i: usize) -> &mut [f32] {
        bytemuck::cast_slice_mut(Arc::make_mut(&mut self.inputs[i]).as_bytes_mut())
    }

    /// Runs one turn on the current inputs; the outputs, in the graph's order, live until dropped.
    pub(super) fn run(&mut self) -> Result<TVec<TValue>, String> {
        let inputs: TVec<TValue> = self
            .inputs
            .iter()
            .map(|t| TValue::from_const(Arc::clone(t)))
            .collect();
        self.state.run(inputs).map_err(|e| format!("{e:#}"))
    }
}

/// An output's values, or why they cannot be read as float32.
pub(super) fn f32s(outputs: &TVec<TValue>, i: usize) -> Result<&[f32], String> {
    let t = outputs
        .get(i)
        .ok_or_else(|| format!("the run returned {} outputs, not {}", outputs.len(), i + 1))?;
    t.try_as_plain_ram()
        .and_then(|v| v.as_slice::<f32>())
        .map_err(|e| format!("output {i} is not float32 in memory: {e:#}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::prelude::tvec;

    /// The plan keeps no reference to the head's inputs once a call is over, so the next call's
    /// features and state are written in place (`input_mut` copies nothing), and they are what
    /// the next call reads.
    #[test]
    fn a_call_leaves_the_inputs_to_the_head() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/monitor-models/tiny/safe_lstm.onnx"
        );
        let bytes = std::fs::read(path).expect("tiny's LSTM");
        let (mut g, ins, outs) = TractGraph::load(&bytes).expect("load");
        assert_eq!((ins.len(), outs.len(), g.input_count()), (3, 3, 3));
        let mut scores = Vec::new();
        for step in 0..4 {
            let before: Vec<*const f32> = (0..3).map(|i| g.input_mut(i).as_ptr()).collect();
            g.input_mut(0).fill(0.1 * step as f32);
            let outputs = g.run().expect("run");
            scores.push(f32s(&outputs, 0).expect("score")[0]);
            drop(outputs);
            assert!(
                g.inputs.iter().all(|t| Arc::strong_count(t) == 1),
                "step {step}"
            );
            let after: Vec<*const f32> = (0..3).map(|i| g.input_mut(i).as_ptr()).collect();
            assert_eq!(
                before, after,
                "step {step}: the inputs stay where they were"
            );
        }
        assert!(scores.windows(2).all(|w| w[0] != w[1]), "{scores:?}");
        assert!(f32s(&tvec![], 0).is_err());
    }
}
