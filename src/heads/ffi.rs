//! One ONNX Runtime session run through the ONNX API table directly, for
//! [`super::Head::run`]. `ort` 2.0.0-rc.14's `Session::run` fetches an `OrtTypeInfo` for every
//! output tensor and never releases it (fixed in rc.15; vigil pinned rc.14 for `ort-tract` 0.5,
//! its tract backend until tract was called directly, `super::tract`): ≈ 200 B per output per
//! call, 100 MB an hour at 50 Hz. Here a run passes the inputs' values, reads each output's data
//! in place, copies it out and releases every object it was handed, on every path. Names are C
//! strings made once at load.

use std::ffi::{c_char, CStr, CString};
use std::ptr;

use ort::session::Session;
use ort::sys::{ONNXTensorElementDataType, OrtApi, OrtStatus, OrtStatusPtr, OrtValue};
use ort::value::Tensor;
use ort::AsPointer;

/// Inputs and outputs a head may have (features and two state tensors; score and two states).
pub(super) const MAX_PORTS: usize = 3;

/// The graph's input and output names, in the graph's order, as the C API takes them.
pub(super) struct Names {
    inputs: Vec<CString>,
    outputs: Vec<CString>,
}

impl Names {
    /// `None` when a name holds a NUL byte or there are more than [`MAX_PORTS`] of either.
    pub(super) fn new(inputs: &[&str], outputs: &[&str]) -> Option<Names> {
        let c = |v: &[&str]| -> Option<Vec<CString>> {
            (v.len() <= MAX_PORTS)
                .then(|| v.iter().map(|s| CString::new(*s).ok()).collect())
                .flatten()
        };
        Some(Names {
            inputs: c(inputs)?,
            outputs: c(outputs)?,
        })
    }
}

/// Pointers to `names`' strings, on the stack (valid while `names` lives).
fn pointers(names: &[CString]) -> [*const c_char; MAX_PORTS] {
    let mut p = [ptr::null(); MAX_PORTS];
    for (p, s) in p.iter_mut().zip(names) {
        *p = s.as_ptr();
    }
    p
}

/// The outputs of one run; each is released when this is dropped, whatever happened.
pub(super) struct Outputs {
    api: &'static OrtApi,
    values: [*mut OrtValue; MAX_PORTS],
}

impl Drop for Outputs {
    fn drop(&mut self) {
        for v in self.values.iter().filter(|v| !v.is_null()) {
            // SAFETY: each non-null value was returned by `Run` for us to own; released once.
            unsafe { (self.api.ReleaseValue)(*v) };
        }
    }
}

/// Turns a status into a message and releases it.
fn check(api: &OrtApi, status: OrtStatusPtr) -> Result<(), String> {
    let s: *mut OrtStatus = status.0;
    if s.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null status is a valid `OrtStatus` we own; its message lives until it is
    // released, after the copy.
    let message = unsafe { CStr::from_ptr((api.GetErrorMessage)(s)) }
        .to_string_lossy()
        .into_owned();
    // SAFETY: released once, and not used after.
    unsafe { (api.ReleaseStatus)(s) };
    Err(message)
}

/// Runs `session` on `inputs` (in the graph's order); every output the graph has is returned.
pub(super) fn run(
    session: &mut Session,
    names: &Names,
    inputs: &[Tensor<f32>],
) -> Result<Outputs, String> {
    let api = ort::api();
    let mut out = Outputs {
        api,
        values: [ptr::null_mut(); MAX_PORTS],
    };
    if inputs.len() != names.inputs.len() {
        return Err(format!(
            "{} inputs given, the graph takes {}",
            inputs.len(),
            names.inputs.len()
        ));
    }
    let (input_names, output_names) = (pointers(&names.inputs), pointers(&names.outputs));
    let mut values: [*const OrtValue; MAX_PORTS] = [ptr::null(); MAX_PORTS];
    for (v, t) in values.iter_mut().zip(inputs) {
        *v = t.ptr();
    }
    // SAFETY: the session pointer is valid for `session`'s life and not used by another thread
    // (`&mut`); names and values are arrays of at least the lengths passed, pointing to live C
    // strings and tensors borrowed for the call; `out.values` has room for every output, and
    // `Run` fills each with a value we then own (released by `Outputs`).
    let status = unsafe {
        (api.Run)(
            session.ptr_mut(),
            ptr::null(),
            input_names.as_ptr(),
            values.as_ptr(),
            inputs.len(),
            output_names.as_ptr(),
            names.outputs.len(),
            out.values.as_mut_ptr(),
        )
    };
    check(api, status)?;
    Ok(out)
}

impl Outputs {
    /// Output `i`'s values, if it is a float tensor (checked here, not trusted).
    pub(super) fn f32s(&self, i: usize) -> Result<&[f32], String> {
        let api = self.api;
        let v = *self
            .values
            .get(i)
            .filter(|v| !v.is_null())
            .ok_or_else(|| format!("the run returned no output {i}"))?;
        let mut ty = ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_UNDEFINED;
        let (mut shape, mut rank): (*const i64, usize) = (ptr::null(), 0);
        // SAFETY: `v` is a live value we own; the call writes the element type and a pointer to
        // the value's own shape (no new object).
        check(api, unsafe {
            (api.GetTensorElementTypeAndShapeDataReference)(v, &mut ty, &mut shape, &mut rank)
        })?;
        if ty != ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT {
            return Err(format!("output {i} is not a float tensor ({ty:?})"));
        }
        let dims: &[i64] = if rank == 0 {
            &[]
        } else if shape.is_null() {
            return Err(format!("output {i} has no shape"));
        } else {
            // SAFETY: non-null, `rank` dimensions owned by the value, read while it lives.
            unsafe { std::slice::from_raw_parts(shape, rank) }
        };
        let n = dims
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(usize::try_from(d).ok()?))
            .ok_or_else(|| format!("output {i} has the shape {dims:?}"))?;
        let mut data: *mut std::ffi::c_void = ptr::null_mut();
        // SAFETY: `v` is a live tensor value; the call writes its data pointer.
        check(api, unsafe { (api.GetTensorMutableData)(v, &mut data) })?;
        if n == 0 {
            return Ok(&[]);
        }
        if data.is_null() || !(data as usize).is_multiple_of(std::mem::align_of::<f32>()) {
            return Err(format!("output {i} has no aligned data"));
        }
        // SAFETY: a float tensor of `n` elements stores `n` contiguous f32 at `data` (checked
        // non-null and aligned), owned by the value, which lives as long as `self`.
        Ok(unsafe { std::slice::from_raw_parts(data.cast::<f32>(), n) })
    }
}
