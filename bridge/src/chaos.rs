//! A misbehaving host, for tests and drills: a zenoh client that holds the run's secret
//! and sends forged and malformed frames on every key the run uses. Nothing it sends may
//! change what the run computes; host A's bridge drops it, and drops it as a host.

use std::time::{Duration, Instant};

use imitate_protocol::messages::{
    BatchHeader, Plain, RoundCommand, WeightsHeader, batch_kind, phase, plain_bytes,
};
use zenoh::Wait;

use crate::frames;
use crate::{BridgeError, JoinReply, JoinRequest, RunInfo, Tls, Token, USER, zenoh_config, zerr};

/// What a frame claims to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tag {
    Rows,
    Labelled,
    Report,
    Roster,
    Leave,
    Control,
    Weights,
    Grant,
}

impl Tag {
    fn byte(self) -> u8 {
        match self {
            Tag::Rows => frames::UP_ROWS,
            Tag::Labelled => frames::UP_LABELLED,
            Tag::Report => frames::UP_REPORT,
            Tag::Roster => frames::UP_ROSTER,
            Tag::Leave => frames::UP_LEAVE,
            Tag::Control => frames::DOWN_CONTROL,
            Tag::Weights => frames::DOWN_WEIGHTS,
            Tag::Grant => frames::DOWN_GRANT,
        }
    }
}

/// The bytes of a `#[repr(C)]` message, as a frame's header.
pub fn header<H: Plain>(h: &H) -> Vec<u8> {
    plain_bytes(h).to_vec()
}

/// A client of host A's bridge that does what no honest host does.
pub struct Hostile {
    session: zenoh::Session,
    base: String,
    info: RunInfo,
    /// The host it joined as last, and the number of its next frame as that host: its
    /// frames are numbered as an honest host's are, so they meet the checks behind that.
    own: std::sync::Mutex<Option<(u32, u64)>>,
}

impl Hostile {
    /// Connects with the run's secret (and TLS files) and asks which run it is.
    pub fn connect(endpoint: &str, secret: &str, tls: Option<&Tls>) -> Result<Self, BridgeError> {
        let mut cfg = crate::base_config(endpoint, tls.map(|t| (t, false)));
        cfg["mode"] = "client".into();
        cfg["connect"] = serde_json::json!({ "endpoints": [endpoint] });
        cfg["transport"]["auth"] =
            serde_json::json!({ "usrpwd": { "user": USER, "password": secret } });
        let session = zenoh::open(zenoh_config(cfg)?)
            .wait()
            .map_err(|e| zerr("connect", e))?;
        let reply = session
            .get("imitate/*/hello")
            .timeout(Duration::from_secs(10))
            .wait()
            .map_err(|e| zerr("query", e))?
            .recv()
            .map_err(|_| BridgeError::Refused("no run answered".into()))?;
        let sample = reply
            .result()
            .map_err(|_| BridgeError::Refused("the run refused hello".into()))?;
        let info: RunInfo = serde_json::from_slice(&sample.payload().to_bytes())
            .map_err(|e| BridgeError::Refused(format!("unreadable hello: {e}")))?;
        Ok(Self {
            base: format!("imitate/{}", info.run_id),
            session,
            info,
            own: std::sync::Mutex::new(None),
        })
    }

    pub fn info(&self) -> &RunInfo {
        &self.info
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// The run's key `key` (`down`, `up/3`, `hello`).
    pub fn key(&self, key: &str) -> String {
        format!("{}/{key}", self.base)
    }

    /// Joins as an honest host would: its own number and token.
    pub fn join(&self, actors: u32, labellers: u32) -> Result<JoinReply, BridgeError> {
        let req = JoinRequest {
            build: self.info.build.clone(),
            schema: self.info.schema.clone(),
            host_name: "hostile".into(),
            actors,
            labellers,
        };
        let reply = self
            .session
            .get(self.key("join"))
            .payload(serde_json::to_vec(&req).unwrap_or_default())
            .timeout(Duration::from_secs(10))
            .wait()
            .map_err(|e| zerr("query", e))?
            .recv()
            .map_err(|_| BridgeError::Refused("no answer to join".into()))?;
        let sample = reply.result().map_err(|e| {
            BridgeError::Refused(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned())
        })?;
        let reply: JoinReply = serde_json::from_slice(&sample.payload().to_bytes())
            .map_err(|e| BridgeError::Refused(format!("unreadable join reply: {e}")))?;
        *self.own.lock().unwrap_or_else(|p| p.into_inner()) = Some((reply.host, 0));
        Ok(reply)
    }

    /// Publishes a frame on the run's key `key` claiming to be `tag` of host `host` (the
    /// next number of the host it joined as, another's a random one).
    pub fn put(
        &self,
        key: &str,
        (tag, host, token): (Tag, u32, &Token),
        header: &[u8],
        payload: Vec<u8>,
    ) -> Result<(), BridgeError> {
        let seq = match self.own.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            Some((own, next)) if *own == host => {
                *next += 1;
                *next - 1
            }
            _ => rand::random(),
        };
        let mut attachment = frames::bare(tag.byte(), host, token, header);
        frames::number(&mut attachment, seq);
        self.session
            .put(self.key(key), payload)
            .attachment(attachment)
            .wait()
            .map_err(|e| zerr("put", e))
    }

    /// For `duration`, over and over: forged commands and weights down (seq and
    /// version at `u64::MAX`, a STOP), forged leaves and rows for other host numbers,
    /// rows of `u32::MAX` with a row's payload, NaN rows, labelled rows without
    /// labellers, unreadable frames, and floods, joining again each time it is dropped.
    /// Rows are of `stride` numbers. How many frames it sent.
    pub fn attack(&self, duration: Duration, stride: usize) -> Result<u64, BridgeError> {
        let started = Instant::now();
        let mut sent = 0u64;
        let row = |v: f32| -> Vec<u8> {
            std::iter::repeat_n(v, stride)
                .flat_map(f32::to_le_bytes)
                .collect()
        };
        while started.elapsed() < duration {
            let me = self.join(1, 0)?;
            let stop = RoundCommand {
                seq: u64::MAX,
                phase: phase::STOP,
                ..Default::default()
            };
            let none = frames::NO_TOKEN;
            self.put("down", (Tag::Control, 0, &none), &header(&stop), Vec::new())?;
            let w = WeightsHeader {
                version: u64::MAX,
                bytes: 8,
                ..Default::default()
            };
            self.put("down", (Tag::Weights, 0, &none), &header(&w), vec![0xff; 8])?;
            sent += 2;
            let mut batch = BatchHeader {
                kind: batch_kind::ROWS,
                rows: 1,
                incarnation: rand::random(),
                claim: rand::random(),
                ..Default::default()
            };
            for host in 1..=me.host + 1 {
                let key = format!("up/{host}");
                let forged: Token = rand::random();
                self.put(&key, (Tag::Leave, host, &forged), &[], Vec::new())?;
                self.put(
                    &key,
                    (Tag::Rows, host, &me.token),
                    &header(&batch),
                    row(1.0),
                )?;
                sent += 2;
            }
            let own = format!("up/{}", me.host);
            let mine = (me.host, &me.token);
            // A node of its own, listed as an honest host lists it, then NaN rows of it.
            let node = rand::random::<u64>();
            let roster = frames::Roster {
                nodes: vec![(node, format!("actor-{}", me.index_base))],
                ..Default::default()
            };
            let listed = serde_json::to_vec(&roster).unwrap_or_default();
            self.put(&own, (Tag::Roster, mine.0, mine.1), &[], listed)?;
            let poisoned = BatchHeader {
                incarnation: node,
                ..batch
            };
            self.put(
                &own,
                (Tag::Rows, mine.0, mine.1),
                &header(&poisoned),
                row(f32::NAN),
            )?;
            sent += 2;
            let me = self.join(1, 0)?;
            let (own, mine) = (format!("up/{}", me.host), (me.host, &me.token));
            batch.rows = u32::MAX;
            self.put(&own, (Tag::Rows, mine.0, mine.1), &header(&batch), row(2.0))?;
            batch.rows = 1;
            self.put(
                &own,
                (Tag::Rows, mine.0, mine.1),
                &header(&batch),
                row(f32::NAN),
            )?;
            self.put(
                &own,
                (Tag::Roster, mine.0, mine.1),
                &[],
                b"{not json".to_vec(),
            )?;
            self.put(
                &own,
                (Tag::Rows, mine.0, mine.1),
                &[1, 2, 3],
                rand_bytes(64),
            )?;
            sent += 4;
            // A flood of rows of a node it never listed, then labelled rows (dropped).
            for _ in 0..2000 {
                self.put(&own, (Tag::Rows, mine.0, mine.1), &header(&batch), row(3.0))?;
                sent += 1;
            }
            self.put(
                &own,
                (Tag::Labelled, mine.0, mine.1),
                &header(&batch),
                row(4.0),
            )?;
            sent += 1;
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(sent)
    }
}

fn rand_bytes(n: usize) -> Vec<u8> {
    (0..n).map(|_| rand::random()).collect()
}
