//! Arbitrary bytes as a GGUF file through the reader `export::tensor_table` / `tensor_types`
//! use (`export::read_gguf`: candle's `gguf_file::Content::read`), then what we take from it:
//! the tensor table, and the action contract in `litevla.contract.json`. What it reads, written
//! back with the export's own writer (`export::gguf::write`) and read again, has the same
//! metadata, and the same tensor table for the tensors that writer stores (F32 and F16).
#![no_main]

#[path = "../common/guarded.rs"]
mod guarded;

use candle_core::quantized::gguf_file::Content;
use candle_core::quantized::GgmlDType;
use libfuzzer_sys::fuzz_target;
use litevla::action::ActionContract;
use litevla::export::gguf::{self, StoreType, TensorHeader};
use litevla::export::{read_gguf, tensor_rows};
use litevla::runtime::llama::CONTRACT_KEY;
use std::collections::{BTreeMap, HashSet};
use std::path::Path;

/// Tensor bytes the round trip writes per input at most (zeros; shapes come from the input).
const DATA_BUDGET: usize = 1 << 20;

/// The metadata by key, each value as its Debug text: that shows the value type and every
/// float exactly, NaN payloads aside (candle's `Value` has no `PartialEq`).
fn metadata(c: &Content) -> BTreeMap<&str, String> {
    c.metadata
        .iter()
        .map(|(k, v)| (k.as_str(), format!("{v:?}")))
        .collect()
}

/// Writes `c` with `export::gguf::write` (its F32 and F16 tensors, by name, within
/// [`DATA_BUDGET`]), reads that back, and compares.
fn round_trip(c: &Content) {
    let meta: Vec<_> = c
        .metadata
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let mut names: Vec<&String> = c.tensor_infos.keys().collect();
    names.sort();
    let mut budget = DATA_BUDGET;
    let tensors: Vec<TensorHeader> = names
        .into_iter()
        .filter_map(|name| {
            let info = &c.tensor_infos[name];
            let (store, elem) = match info.ggml_dtype {
                GgmlDType::F32 => (StoreType::F32, 4),
                GgmlDType::F16 => (StoreType::F16, 2),
                _ => return None,
            };
            let dims = info.shape.dims();
            let bytes = dims
                .iter()
                .try_fold(elem, |n: usize, d| n.checked_mul(*d))?;
            budget = budget.checked_sub(bytes)?;
            Some(TensorHeader {
                name: name.clone(),
                shape: dims.to_vec(),
                store,
            })
        })
        .collect();
    let mut out = std::io::Cursor::new(Vec::new());
    gguf::write(
        &mut out,
        Path::new("round-trip.gguf"),
        &meta,
        &tensors,
        |i| Ok(vec![0; tensors[i].n_bytes() as usize]),
    )
    .unwrap_or_else(|e| panic!("the writer refuses what the reader read: {e}"));
    out.set_position(0);
    let back = read_gguf(&mut out, "round-trip.gguf")
        .unwrap_or_else(|e| panic!("the reader refuses what the writer wrote: {e}"));
    assert_eq!(metadata(&back), metadata(c), "metadata");
    let kept: HashSet<&str> = tensors.iter().map(|t| t.name.as_str()).collect();
    let want: Vec<_> = tensor_rows(c)
        .into_iter()
        .filter(|r| kept.contains(r.name.as_str()))
        .collect();
    assert_eq!(tensor_rows(&back), want, "tensor table");
}

fuzz_target!(init: guarded::abort_unless_guarded(), |data: &[u8]| {
    let read = read_gguf(&mut std::io::Cursor::new(data), "fuzz.gguf");
    let Ok(c) = read else {
        return;
    };
    let rows = tensor_rows(&c);
    assert_eq!(rows.len(), c.tensor_infos.len());
    if let Some(Ok(json)) = c.metadata.get(CONTRACT_KEY).map(|v| v.to_string()) {
        let _ = ActionContract::from_json(json, "fuzz.gguf");
    }
    round_trip(&c);
});
