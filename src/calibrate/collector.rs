//! The activation statistics llama-imatrix collects (tools/imatrix/imatrix.cpp,
//! `IMatrixCollector::collect_imatrix`), taken from llama.cpp's eval callback: for every matrix
//! multiplication by a `blk.*` weight (and `output.weight` when asked), per input column the
//! sum of x^2 over the input's rows, and the number of rows. Hooked into mtmd's vision encoder
//! too, it collects the mmproj's `v.blk.*` and `mm.*` weights, which no stock tool does.
//!
//! Two departures from stock, both for frames: batches under 16 rows are kept (a frame's prompt
//! text and answer are short batches, and they are the rows the gate scores), and each batch's
//! x^2 can carry a weight (the answer rows'). Sums accumulate in f64 (stock: f32).

use crate::runtime::llama::EvalHook;
use llama_cpp_sys_2 as sys;
use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::ffi::{c_void, CStr};

/// One weight's statistics: `sums[mat * n_in + j]` for column j of matrix `mat` (one matrix for
/// a dense weight), and the rows seen.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stat {
    pub sums: Vec<f64>,
    pub rows: u64,
}

/// Shared with llama.cpp through [`Collector::hook`]; every field is interior-mutable because
/// the callback only ever holds a shared reference.
pub struct Collector {
    stats: RefCell<BTreeMap<String, Stat>>,
    weight: Cell<f64>,
    process_output: bool,
    error: RefCell<Option<String>>,
    scratch: RefCell<Vec<u8>>,
}

impl Collector {
    /// `process_output`: also collect the output projection's input (llama-imatrix
    /// `--process-output`). SmolVLM ties it to the token embedding, whose matmul is then named
    /// `token_embd.weight`, a name stock's collector does not know; the quantizer looks it up
    /// by that name all the same.
    pub fn new(process_output: bool) -> Box<Self> {
        Box::new(Self {
            stats: RefCell::default(),
            weight: Cell::new(1.0),
            process_output,
            error: RefCell::default(),
            scratch: RefCell::default(),
        })
    }

    /// The eval hook; valid while `self` lives at this address (`new` boxes it for that).
    pub fn hook(&self) -> EvalHook {
        EvalHook {
            callback: Some(callback),
            user_data: self as *const Self as *mut c_void,
        }
    }

    /// The weight of x^2 for the rows decoded next.
    pub fn set_weight(&self, w: f64) {
        self.weight.set(w);
    }

    /// The first thing that went wrong inside the callback (it cannot return an error), if any.
    pub fn take_error(&self) -> Option<String> {
        self.error.borrow_mut().take()
    }

    pub fn into_stats(self) -> BTreeMap<String, Stat> {
        self.stats.into_inner()
    }

    fn wants(&self, t: &sys::ggml_tensor) -> bool {
        if t.op != sys::GGML_OP_MUL_MAT || t.src[0].is_null() || t.src[1].is_null() {
            return false;
        }
        // SAFETY: non-null sources of a live graph node.
        let (src0, src1) = unsafe { (&*t.src[0], &*t.src[1]) };
        let name = weight_name(src0);
        src1.type_ == sys::GGML_TYPE_F32
            && (name.starts_with("blk.")
                || name.starts_with("v.blk.")
                || name.starts_with("mm.")
                || (self.process_output
                    && matches!(name.as_str(), "output.weight" | "token_embd.weight")))
    }

    /// Adds one matmul's input rows; the layout loop is stock's.
    ///
    /// # Safety
    /// `t` is a MUL_MAT node [`Self::wants`] accepted, computed, with live sources.
    unsafe fn collect(&self, t: &sys::ggml_tensor) -> Result<(), String> {
        let (src0, src1) = unsafe { (&*t.src[0], &*t.src[1]) };
        let name = weight_name(src0);
        if src1.nb[0] != std::mem::size_of::<f32>() {
            return Err(format!("{name}: input rows are not contiguous"));
        }
        let mut scratch = self.scratch.borrow_mut();
        // SAFETY: the input is computed; a host buffer is read in place, any other is copied.
        let data: *const u8 = unsafe {
            if sys::ggml_backend_buffer_is_host(src1.buffer) {
                src1.data as *const u8
            } else {
                let n = sys::ggml_nbytes(src1);
                scratch.resize(n, 0);
                sys::ggml_backend_tensor_get(src1, scratch.as_mut_ptr() as *mut c_void, 0, n);
                scratch.as_ptr()
            }
        };
        let mut stats = self.stats.borrow_mut();
        let n = src1.ne[0] as usize * (src0.ne[2] * src0.ne[3]) as usize;
        let e = stats.entry(name.clone()).or_insert_with(|| Stat {
            sums: vec![0.0; n],
            rows: 0,
        });
        if e.sums.len() != n {
            return Err(format!(
                "{name}: inconsistent input width ({} then {n})",
                e.sums.len()
            ));
        }
        // SAFETY: data holds src1's bytes (in place or copied).
        unsafe { add_rows(e, data, src0, src1, self.weight.get()) };
        if e.sums.iter().any(|v| !v.is_finite()) {
            return Err(format!("{name}: non-finite activations"));
        }
        Ok(())
    }
}

/// Adds `w * x^2` of every row of `src1` (its bytes at `data`) to `e`, per matrix of `src0`
/// (stock's layout loop: 3-D inputs to a 2-D weight are flattened).
///
/// # Safety
/// `data` holds `src1`'s bytes with its strides; `e.sums` has `src1.ne[0]` values per matrix.
unsafe fn add_rows(
    e: &mut Stat,
    data: *const u8,
    src0: &sys::ggml_tensor,
    src1: &sys::ggml_tensor,
    w: f64,
) {
    let n_in = src1.ne[0] as usize;
    let n_mat = (src0.ne[2] * src0.ne[3]) as usize;
    for i3 in 0..src1.ne[3] {
        for i2 in 0..src1.ne[2] {
            let mat = ((i3 % src0.ne[3]) * src0.ne[2] + (i2 % src0.ne[2])) as usize;
            let acc = &mut e.sums[mat * n_in..(mat + 1) * n_in];
            for row in 0..src1.ne[1] {
                let off =
                    row as usize * src1.nb[1] + i2 as usize * src1.nb[2] + i3 as usize * src1.nb[3];
                // SAFETY: n_in contiguous f32s at this row's offset inside the tensor.
                let x = unsafe { std::slice::from_raw_parts(data.add(off) as *const f32, n_in) };
                for (a, &v) in acc.iter_mut().zip(x) {
                    *a += w * f64::from(v) * f64::from(v);
                }
            }
        }
    }
    let rows: i64 = src1.ne[1..].iter().product();
    e.rows += rows as u64 / n_mat as u64;
}

/// The weight's own name: the scheduler names copies of it `BACKEND#name#N` (stock's
/// `filter_tensor_name`).
fn weight_name(t: &sys::ggml_tensor) -> String {
    // SAFETY: ggml keeps names NUL-terminated within the 64-byte field.
    let full = unsafe { CStr::from_ptr(t.name.as_ptr()) }.to_string_lossy();
    match full.split_once('#') {
        Some((_, rest)) => rest.split('#').next().unwrap_or(rest).to_string(),
        None => full.into_owned(),
    }
}

/// llama.cpp's `cb_eval`: asked whether a node is wanted, then handed each wanted node once
/// computed. Returning false from the second call would stop the graph, so errors are kept
/// for [`Collector::take_error`] and the graph goes on.
unsafe extern "C" fn callback(t: *mut sys::ggml_tensor, ask: bool, user_data: *mut c_void) -> bool {
    // SAFETY: user_data is the Collector behind the hook, alive while the context is (the
    // hook's contract); t is a live node.
    let (c, t) = unsafe { (&*(user_data as *const Collector), &*t) };
    if ask {
        return c.wants(t);
    }
    if c.error.borrow().is_some() {
        return true;
    }
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| unsafe { c.collect(t) }))
        .unwrap_or_else(|_| Err("the activation collector panicked".into()));
    if let Err(e) = r {
        *c.error.borrow_mut() = Some(e);
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn named(name: &str) -> sys::ggml_tensor {
        // SAFETY: ggml_tensor is plain data; all-zero is a valid (empty) value.
        let mut t: sys::ggml_tensor = unsafe { std::mem::zeroed() };
        for (d, s) in t.name.iter_mut().zip(name.bytes()) {
            *d = s as std::ffi::c_char;
        }
        t
    }

    #[test]
    fn scheduler_copies_are_named_after_their_weight() {
        assert_eq!(
            weight_name(&named("blk.3.ffn_down.weight")),
            "blk.3.ffn_down.weight"
        );
        assert_eq!(
            weight_name(&named("CPU#blk.0.attn_q.weight#0")),
            "blk.0.attn_q.weight"
        );
        assert_eq!(weight_name(&named("CUDA0#output.weight")), "output.weight");
    }

    /// A 2-row F32 input to a dense `blk.*` weight is summed per column with the batch's
    /// weight; the output weight is asked for only with process_output; other ops never.
    #[test]
    fn sums_squares_per_column_with_the_batch_weight() {
        let c = Collector::new(false);
        let mut w = named("blk.0.attn_q.weight");
        w.ne = [3, 4, 1, 1];
        let mut x = named("attn_norm-0");
        let data = [1.0f32, 2.0, 3.0, -1.0, 0.5, 2.0];
        x.type_ = sys::GGML_TYPE_F32;
        x.ne = [3, 2, 1, 1];
        x.nb = [4, 12, 24, 24];
        let mut mm = named("Qcur-0");
        mm.op = sys::GGML_OP_MUL_MAT;
        mm.src[0] = &mut w;
        mm.src[1] = &mut x;
        assert!(c.wants(&mm));
        let mut e = Stat {
            sums: vec![0.0; 3],
            rows: 0,
        };
        // SAFETY: `data` is x's 2 x 3 floats with x's strides.
        unsafe { add_rows(&mut e, data.as_ptr() as *const u8, &w, &x, 2.0) };
        unsafe { add_rows(&mut e, data.as_ptr() as *const u8, &w, &x, 1.0) };
        assert_eq!(e.sums, vec![6.0, 12.75, 39.0]);
        assert_eq!(e.rows, 4);
        let mut out = named("output.weight");
        out.ne = [3, 4, 1, 1];
        mm.src[0] = &mut out;
        assert!(!c.wants(&mm));
        assert!(Collector::new(true).wants(&mm));
        mm.op = sys::GGML_OP_ADD;
        assert!(!Collector::new(true).wants(&mm));
        mm.op = sys::GGML_OP_MUL_MAT;
        mm.src[0] = &mut w;
        let mut vision = named("v.blk.1.ffn_down.weight");
        vision.ne = [3, 4, 1, 1];
        mm.src[0] = &mut vision;
        assert!(c.wants(&mm));
        let mut tied = named("token_embd.weight");
        tied.ne = [3, 4, 1, 1];
        mm.src[0] = &mut tied;
        assert!(!c.wants(&mm) && Collector::new(true).wants(&mm));
        let mut x16 = x;
        x16.type_ = sys::GGML_TYPE_F16;
        mm.src[1] = &mut x16;
        assert!(!Collector::new(true).wants(&mm));
    }
}
