//! The end-to-end tests: the real `lidarspace` binary on a port-0 listener, spoken to
//! by real clients. One test binary (one link for all of them); each module is one
//! area of the service. Three files are binaries of their own, run one after the other:
//! `overload` measures throughput and `gateway` checks device stamps against real time
//! (both must not share the cores with other tests), and `fuzz_corpus` installs a counting
//! global allocator.

mod common;

mod api;
mod authz;
mod binary;
mod calibration;
mod carmen;
mod cluster;
mod crash;
mod disk;
mod history;
mod hostile;
mod interop;
mod limits;
mod live;
mod mqtt;
mod openapi;
mod people;
mod replay;
mod store;
mod tickets;
mod webhooks;
mod zones;
