//! What users read: the files of a forward run, a study's statistics and report.md, and the
//! SVG figures.

pub mod figures;
pub mod numerics;
pub mod simulation;
pub mod study;
pub mod warnings;
