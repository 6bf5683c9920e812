//! burn modules of WM-UniT: shared blocks (`nn`), the UniT tokenizer (`unit`).

pub mod nn;
pub mod unit;
