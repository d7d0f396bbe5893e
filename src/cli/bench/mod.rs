//! `hvs bench ...`: measurements that are not part of the library.

pub mod cyclictest;
pub mod latency;
