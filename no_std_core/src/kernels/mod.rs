//! Compute kernels. Every kernel writes into caller-provided slices, never allocates, and documents its formula,
//! shapes, layout and scratch requirement. Each has a plain reference implementation (`*_ref`) and tests against it
//! over odd sizes (0, 1, 7, 17, 129) and graph edge cases (no edges, isolated nodes, one node taking all edges,
//! duplicate edges).
//!
//! Layout everywhere: row-major, one row per node (or edge, or pixel), `H` floats per row unless stated.
//! Shape violations are programming errors, checked once at the top of each kernel (`# Panics`).

pub mod act;
pub mod conv;
pub mod csr;
pub mod egcn;
pub mod gatv2;
pub mod gemm;
pub mod layernorm;
pub mod linear;
pub mod softmax;

#[cfg(test)]
pub(crate) mod testutil;
