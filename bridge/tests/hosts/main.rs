//! The bridge's integration tests, in one test binary (each binary links zenoh and the
//! TLS stack again: two binaries cost the test build about 11 s of CPU more than one, AMD
//! EPYC, 2 cores): host A's bridge and joining hosts on loopback, in this process.

mod common;
mod hostile;
mod tls;
