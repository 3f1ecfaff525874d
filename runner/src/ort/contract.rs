//! Checks of a loaded graph's inputs and outputs (names and types) against
//! [`cbem_core::contract`], so that a graph from another project fails at load time with a
//! message instead of at the first run with onnxruntime's.

use crate::error::{Error, Result};
use cbem_core::contract::{
    CBEM_INPUTS, CBEM_OUTPUT, CBEM_RIGHT_INPUT, CORE_INPUTS, CORE_OUTPUTS, SEED_INPUTS,
    STATS_INPUTS,
};
use ort::session::Session;
use ort::value::{TensorElementType, ValueType};
use std::path::Path;

/// Checks the core graph of the model in `dir` and returns whether it has the optional
/// [`STATS_INPUTS`].
pub fn check_core(dir: &Path, session: &Session) -> Result<bool> {
    check_core_inputs(dir, session, &CORE_INPUTS)
}

/// Checks a core-like graph: image inputs `inputs` (besides the optional statistics) and the
/// core's outputs; returns whether it has the [`STATS_INPUTS`].
fn check_core_inputs(dir: &Path, session: &Session, inputs: &[&str]) -> Result<bool> {
    // onnxruntime lists an initializer that is also a graph input among the overridable
    // initializers, not the inputs; both places are looked at so that either listing works.
    let stats_types: Vec<(String, ValueType)> = session
        .inputs()
        .iter()
        .map(|o| (o.name().to_string(), o.dtype().clone()))
        .chain(
            session
                .overridable_initializers()
                .iter()
                .map(|o| (o.name().to_string(), o.dtype().clone())),
        )
        .filter(|(n, _)| STATS_INPUTS.contains(&n.as_str()))
        .collect();
    let has_stats = check_stats(dir, &stats_types)?;
    check_outlets(
        dir,
        "input",
        session
            .inputs()
            .iter()
            .filter(|o| !STATS_INPUTS.contains(&o.name()))
            .map(|o| (o.name(), o.dtype())),
        inputs,
    )?;
    check_outlets(
        dir,
        "output",
        session.outputs().iter().map(|o| (o.name(), o.dtype())),
        &CORE_OUTPUTS,
    )?;
    Ok(has_stats)
}

/// Checks the seeded last-stage graph of the model in `dir`: the core's inputs plus
/// [`SEED_INPUTS`], the core's outputs, and the statistics inputs (the runner feeds them).
pub fn check_core_last(dir: &Path, session: &Session) -> Result<()> {
    if !check_core_inputs(
        dir,
        session,
        &[
            CORE_INPUTS[0],
            CORE_INPUTS[1],
            SEED_INPUTS[0],
            SEED_INPUTS[1],
        ],
    )? {
        return Err(Error::model(
            dir,
            "seeded last-stage graph lacks the statistics inputs",
        ));
    }
    Ok(())
}

/// Checks the CBEM graph of the model in `dir`; returns whether it also takes the right view's
/// disparity ([`CBEM_RIGHT_INPUT`], a CBEM with the left-right input).
pub fn check_cbem(dir: &Path, session: &Session) -> Result<bool> {
    let inputs = session.inputs();
    let takes_right = inputs.iter().any(|o| o.name() == CBEM_RIGHT_INPUT);
    let mut want = CBEM_INPUTS.to_vec();
    if takes_right {
        want.push(CBEM_RIGHT_INPUT);
    }
    check_outlets(
        dir,
        "CBEM input",
        inputs.iter().map(|o| (o.name(), o.dtype())),
        &want,
    )?;
    check_outlets(
        dir,
        "CBEM output",
        session.outputs().iter().map(|o| (o.name(), o.dtype())),
        &[CBEM_OUTPUT],
    )?;
    Ok(takes_right)
}

/// Checks the optional [`STATS_INPUTS`] found in a graph: both or neither, each an f32 tensor of
/// rank 2 (declared [1, 3]). Returns whether the graph has them.
fn check_stats(dir: &Path, found: &[(String, ValueType)]) -> Result<bool> {
    let mut names: Vec<&str> = found.iter().map(|(n, _)| n.as_str()).collect();
    names.sort_unstable();
    names.dedup();
    if names.is_empty() {
        return Ok(false);
    }
    if names.len() != STATS_INPUTS.len() {
        return Err(Error::model(
            dir,
            format!(
                "graph has {names:?} but optional stats inputs come as the pair {STATS_INPUTS:?}"
            ),
        ));
    }
    for (name, ty) in found {
        let ok = matches!(ty, ValueType::Tensor { ty, shape, .. }
            if *ty == TensorElementType::Float32 && shape.len() == 2);
        if !ok {
            return Err(Error::model(
                dir,
                format!("graph input {name:?} is {ty}, the contract wants f32 [1,3]"),
            ));
        }
    }
    Ok(true)
}

/// Checks that a graph's inputs or outputs are exactly `want`, all f32 tensors of rank 4.
fn check_outlets<'a>(
    dir: &Path,
    kind: &str,
    got: impl Iterator<Item = (&'a str, &'a ValueType)>,
    want: &[&str],
) -> Result<()> {
    let got: Vec<(&str, &ValueType)> = got.collect();
    let names: Vec<&str> = got.iter().map(|(n, _)| *n).collect();
    let mut sorted_got = names.clone();
    sorted_got.sort_unstable();
    let mut sorted_want = want.to_vec();
    sorted_want.sort_unstable();
    if sorted_got != sorted_want {
        return Err(Error::model(
            dir,
            format!("graph {kind}s are {names:?} but a core model must have {want:?} (not a cbem core model?)"),
        ));
    }
    for (name, ty) in got {
        let ok = match ty {
            ValueType::Tensor { ty, shape, .. } => {
                *ty == TensorElementType::Float32 && shape.len() == 4
            }
            _ => false,
        };
        if !ok {
            return Err(Error::model(
                dir,
                format!("graph {kind} {name:?} is {ty}, the contract wants f32 [1,1,H,W]"),
            ));
        }
    }
    Ok(())
}
