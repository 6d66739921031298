//! What crosses the bridge: a tag byte, the sending host's number and its token, the
//! frame's number in its direction ([`Sequenced`]), then the message's `#[repr(C)]`
//! header, in the zenoh sample's attachment; rows, weights or a node list as its payload.
//!
//! Frames are numbered because a link can break under zenoh's session (a cut cable, a
//! lease that expires; zenoh 1.10.2's TLS link did under two-way load until
//! `vendor/zenoh-link-tls`) and zenoh reconnects it, taking frames with it: a receiver that
//! sees a number skipped knows the other side's frames are incomplete and treats the
//! host as lost, where it would otherwise wait for rows or credit that never come.
//!
//! The token is the random one host A issued the host when it joined
//! ([`crate::JoinReply::token`]): a frame whose token is not its host's is dropped, so no
//! other client can speak for a host (host A's own frames carry none: only host A may
//! publish down, which its router's access control enforces).

use imitate_protocol::messages::{Plain, plain_bytes, plain_from};
use serde::{Deserialize, Serialize};

use crate::Token;

/// A joined host's transition batch (`BatchHeader`, rows as f32 bytes).
pub const UP_ROWS: u8 = 1;
/// A joined host's labelled batch (its own labellers labelled it).
pub const UP_LABELLED: u8 = 2;
/// An `ActorReport` (no payload).
pub const UP_REPORT: u8 = 3;
/// The joined host's live nodes ([`Roster`] as JSON).
pub const UP_ROSTER: u8 = 4;
/// The joined host leaves (its roles have stopped).
pub const UP_LEAVE: u8 = 5;
/// A `RoundCommand`.
pub const DOWN_CONTROL: u8 = 11;
/// A `WeightsHeader`, the checkpoint bytes as payload.
pub const DOWN_WEIGHTS: u8 = 12;
/// A `Grant`.
pub const DOWN_GRANT: u8 = 13;
/// Host A's live nodes and the hosts it knows ([`Roster`] as JSON).
pub const DOWN_ROSTER: u8 = 14;
/// Data messages of host `host` republished so far (a u64 after the host number).
pub const DOWN_ACK: u8 = 15;

/// A host's live nodes, sent every heartbeat.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Roster {
    /// (incarnation, node name) of every live node but the bridge's own.
    pub nodes: Vec<(u64, String)>,
    /// Host A only: the joined hosts it knows, and its epoch.
    pub hosts: Vec<u32>,
    pub epoch: u64,
}

/// The token of host A's frames (only host A publishes down).
pub const NO_TOKEN: Token = [0; 16];

/// Where a frame's number lies, and what precedes its header: tag, host, token, number.
const SEQ_AT: usize = 1 + 4 + std::mem::size_of::<Token>();
const PREFIX: usize = SEQ_AT + 8;

/// The attachment: tag, host, token, header bytes.
pub fn attachment<H: Plain>(tag: u8, host: u32, token: &Token, header: &H) -> Vec<u8> {
    bare(tag, host, token, plain_bytes(header))
}

/// An attachment whose header is `extra`'s bytes (none, or a count).
pub fn bare(tag: u8, host: u32, token: &Token, extra: &[u8]) -> Vec<u8> {
    let mut a = Vec::with_capacity(PREFIX + extra.len());
    a.push(tag);
    a.extend_from_slice(&host.to_le_bytes());
    a.extend_from_slice(token);
    // The frame's number: [`Sequenced::put`] writes it.
    a.extend_from_slice(&0u64.to_le_bytes());
    a.extend_from_slice(extra);
    a
}

/// Writes frame number `seq` into an attachment of [`bare`] or [`attachment`].
pub fn number(attachment: &mut [u8], seq: u64) {
    if let Some(at) = attachment.get_mut(SEQ_AT..PREFIX) {
        at.copy_from_slice(&seq.to_le_bytes());
    }
}

/// One direction's publisher, numbering the frames it sends from 0 (under one lock, so
/// frames sent from several threads are numbered in the order they are put).
pub struct Sequenced {
    publisher: zenoh::pubsub::Publisher<'static>,
    next: std::sync::Mutex<u64>,
}

impl Sequenced {
    pub fn new(publisher: zenoh::pubsub::Publisher<'static>) -> Self {
        Self {
            publisher,
            next: std::sync::Mutex::new(0),
        }
    }

    /// Sends a frame (an attachment of [`bare`] or [`attachment`]) with the next number.
    pub fn put(&self, mut attachment: Vec<u8>, payload: Vec<u8>) -> Result<(), crate::BridgeError> {
        let mut next = self.next.lock().unwrap_or_else(|p| p.into_inner());
        number(&mut attachment, *next);
        put(&self.publisher, attachment, payload)?;
        *next += 1;
        Ok(())
    }
}

/// Checks frame numbers as they arrive: `None` while they follow on, or the number that
/// was skipped (the first frame seen sets where they start).
#[derive(Debug, Default)]
pub struct Gaps {
    next: Option<u64>,
}

impl Gaps {
    pub fn check(&mut self, seq: u64) -> Option<u64> {
        let gap = self.next.filter(|&n| n != seq);
        self.next = Some(seq.wrapping_add(1));
        gap
    }
}

/// One message as it arrived: tag, host, token, header bytes, payload.
#[derive(Debug)]
pub struct Frame {
    pub tag: u8,
    pub host: u32,
    pub token: Token,
    /// Its number in its direction.
    pub seq: u64,
    pub header: Vec<u8>,
    pub payload: Vec<u8>,
}

impl Frame {
    /// Splits an attachment; `None` for one too short to hold a tag, a host and a token.
    pub fn parse(attachment: &[u8], payload: Vec<u8>) -> Option<Self> {
        if attachment.len() < PREFIX {
            return None;
        }
        Some(Self {
            tag: attachment[0],
            host: u32::from_le_bytes(attachment[1..5].try_into().ok()?),
            token: attachment[5..SEQ_AT].try_into().ok()?,
            seq: u64::from_le_bytes(attachment[SEQ_AT..PREFIX].try_into().ok()?),
            header: attachment[PREFIX..].to_vec(),
            payload,
        })
    }

    /// Bytes this frame holds (what a host's queue at host A is charged).
    pub fn size(&self) -> usize {
        self.header.len() + self.payload.len()
    }

    pub fn header<H: Plain>(&self) -> Option<H> {
        plain_from(&self.header)
    }

    /// The payload as f32 rows (a payload of another length is cut to whole floats).
    pub fn floats(&self, out: &mut Vec<f32>) {
        let n = self.payload.len() / 4;
        out.clear();
        out.resize(n, 0.0);
        // SAFETY: `out` holds n f32s, 4n bytes; the payload has at least 4n bytes; every
        // bit pattern is an f32.
        unsafe {
            std::ptr::copy_nonoverlapping(
                self.payload.as_ptr(),
                out.as_mut_ptr().cast::<u8>(),
                n * 4,
            );
        }
    }
}

/// Sends one message on a bridge's publisher (blocking while zenoh's queue is full).
pub fn put(
    publisher: &zenoh::pubsub::Publisher<'static>,
    attachment: Vec<u8>,
    payload: Vec<u8>,
) -> Result<(), crate::BridgeError> {
    use zenoh::Wait;
    publisher
        .put(payload)
        .attachment(attachment)
        .wait()
        .map_err(|e| crate::zerr("put", e))
}

/// The bytes of f32 rows, as they lie in memory.
pub fn float_bytes(rows: &[f32]) -> Vec<u8> {
    // SAFETY: f32 has no padding: its 4 bytes each are initialised.
    unsafe { std::slice::from_raw_parts(rows.as_ptr().cast::<u8>(), std::mem::size_of_val(rows)) }
        .to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;
    use imitate_protocol::messages::BatchHeader;

    #[test]
    fn a_frame_round_trips() {
        let h = BatchHeader {
            kind: 0,
            rows: 2,
            claim: 5,
            incarnation: 77,
            ..Default::default()
        };
        let rows = [1.0f32, -2.5, f32::from_bits(0x7fc0_0001)];
        let token = [9; 16];
        let f = Frame::parse(&attachment(UP_ROWS, 3, &token, &h), float_bytes(&rows)).unwrap();
        assert_eq!((f.tag, f.host, f.token), (UP_ROWS, 3, token));
        assert_eq!(f.header::<BatchHeader>(), Some(h));
        let mut out = Vec::new();
        f.floats(&mut out);
        assert_eq!(out.len(), 3);
        assert_eq!(out[2].to_bits(), 0x7fc0_0001);
        assert!(Frame::parse(&[1, 2], Vec::new()).is_none());
        // A frame without a whole token and number is not read.
        assert!(Frame::parse(&bare(UP_LEAVE, 3, &token, &[])[..28], Vec::new()).is_none());
        let mut gaps = Gaps::default();
        assert_eq!(
            [5, 6, 7, 9, 10].map(|s| gaps.check(s)),
            [None, None, None, Some(8), None]
        );
    }
}
