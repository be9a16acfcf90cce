//! istnet-edge: category-level 6D object pose estimation (IST-Net) for robot
//! CPUs, from a depth camera to a serial line.
//!
//! Read top to bottom, the modules follow the data path:
//!
//! - [`math`], [`pose`]: vectors, rotations, poses and the six NOCS
//!   categories with their symmetry rules (no_std).
//! - [`frame`]: the RGB-D [`Frame`](frame::Frame) and its intrinsics.
//! - [`annotation`]: ground truth that can travel with a frame (mask, NOCS
//!   map, instance labels).
//! - [`sim`]: the simulator that renders tabletop scenes with ground truth.
//! - [`recording`]: NOCS-layout recordings on disk, writer and reader.
//! - [`camera`]: the [`Source`](camera::Source) trait and its sources
//!   (simulator, replay of a recording, RealSense and OAK cameras behind
//!   the `realsense` and `oak` features), device-buffer conversion, the
//!   capture thread and hot-unplug reconnection.
//! - [`inspect`]: recording summaries and overlay pictures for people.
//! - [`segment`]: the [`Segmenter`](segment::Segmenter) trait (frame in,
//!   instance masks out), the recorded-mask segmenter, and the tabletop
//!   regions found from depth alone ([`segment::tabletop`]).
//! - [`classify`]: a tabletop region's classifier inputs (crop, mask,
//!   shape against the plane) and the seven classes.
//! - [`prep`]: one object's network inputs from a frame and its mask
//!   (crop, sampled pixels, points, PointNet++ indices), shared by the
//!   runtime and the training data writer.
//! - [`dataset`]: training samples through [`prep`], with targets and
//!   augmentations, as `.npy` shards (`istnet dataset`).
//! - [`model`]: the network in tract: an exported graph made into a
//!   runnable plan, with kernels for the operators tract runs slowly: the
//!   `istnet-kernels` crate (feature `model`, on by default).
//! - [`estimator`]: an exported model checked, made into plans once, and
//!   run on a frame's prepared objects in batches.
//! - [`post`]: raw outputs to poses, or the reason they are not.
//! - [`tracker`]: object ids across frames, optional smoothing.
//! - [`pipeline`]: source, inference and output threads joined by
//!   latest-wins hand-offs; faults counted; the run's summary.
//! - [`output`]: where poses go: the serial protocol, JSON lines,
//!   `istnet eval`'s results file, overlay pictures.
//! - [`protocol`]: the serial pose stream's wire format, encoder and
//!   streaming decoder: the `istnet-protocol` crate (no_std, no
//!   allocation; docs/PROTOCOL.md), which controller firmware uses alone.
//! - [`sink`]: pose outputs; [`PoseStream`](sink::PoseStream) frames a
//!   frame's poses for the wire.
//! - [`spec`]: the command line's source and output specs
//!   (`sim[:SEED]`, `replay:DIR`, `serial:PATH@BAUD`, ...), parsed.
//! - [`board`]: the robot boards' profiles (`boards/*.toml`): what a
//!   board builds, runs and should expect; `istnet run --board`.
//! - [`eval`]: the REAL275 evaluation protocol (3D IoU in the published,
//!   corrected and exact forms, pose errors, AP grids) and its reports.
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(unsafe_op_in_unsafe_fn)]

pub mod math;
pub mod pose;
pub use istnet_protocol as protocol;

#[cfg(feature = "std")]
pub mod annotation;
#[cfg(feature = "std")]
pub mod board;
#[cfg(feature = "std")]
pub mod camera;
#[cfg(feature = "std")]
pub mod classify;
#[cfg(feature = "std")]
pub mod dataset;
#[cfg(feature = "model")]
pub mod estimator;
#[cfg(feature = "std")]
pub mod eval;
#[cfg(feature = "std")]
pub mod frame;
#[cfg(feature = "std")]
pub mod inspect;
#[cfg(feature = "model")]
pub use istnet_kernels as model;
#[cfg(feature = "model")]
pub mod output;
#[cfg(feature = "model")]
pub mod pipeline;
#[cfg(feature = "model")]
pub mod post;
#[cfg(feature = "std")]
pub mod prep;
#[cfg(feature = "std")]
pub mod recording;
#[cfg(feature = "std")]
pub mod segment;
#[cfg(feature = "std")]
pub mod sim;
#[cfg(feature = "std")]
pub mod sink;
#[cfg(feature = "std")]
pub mod spec;
#[cfg(feature = "model")]
pub mod tracker;
