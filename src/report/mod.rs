//! Reports for people: tables, CSV files and SVG line plots, written without any plotting
//! dependency.

pub mod plot;
