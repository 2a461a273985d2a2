//! ursa: unsupervised robotic sorting as a service.
//!
//! The crate has two halves (see ARCHITECTURE.md):
//! - science without I/O: [`cluster`], [`metrics`], [`semantic`], [`robot`], [`trajopt`],
//!   [`views`], [`stereo`], [`datagen`], [`work`] (costs and cooperative interruption);
//! - the service around it: [`service`] (the one core both transports call), [`store`]
//!   (persistence behind a trait), [`http`] and [`grpc`] (the two faces), [`cli`].

pub mod bench;
pub mod cli;
pub mod cluster;
pub mod datagen;
pub mod eval;
pub mod features;
pub mod grpc;
pub mod http;
pub mod metrics;
pub mod model;
pub mod robot;
pub mod semantic;
pub mod server;
pub mod service;
pub mod sorting;
pub mod stereo;
pub mod store;
pub mod telemetry;
pub mod trajopt;
pub mod views;
pub mod web;
pub mod work;
pub mod worker;
