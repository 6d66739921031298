//! TensorBoard's event files, written beside `log.csv` (`<run>/tensorboard/`), so
//! `tensorboard --logdir runs` shows every run, live while it runs.
//!
//! One file per learner process (`events.out.tfevents.<seconds>.<host>.<pid>.imitate`; a
//! resume opens another, which TensorBoard reads with the first): TFRecord framing (the
//! length, its masked CRC-32C, the record, its masked CRC-32C) around TensorFlow's `Event`
//! protobuf. The first event carries the file version, the second the run's config as
//! text (TensorBoard's text plugin); then each finished round writes every `log.csv`
//! column as a scalar, stepped by the labelled rows of the dataset (BC, DAgger) or the env
//! steps (PPO), and the evaluation return's spread (`eval/return_mean_minus_std`,
//! `eval/return_mean_plus_std`). Each round is flushed, so a killed run leaves at most a
//! torn last record, which TensorBoard's reader skips.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use prost::Message;

use crate::log::RoundRecord;

/// TensorFlow's `Event` (tensorflow/core/util/event.proto): the fields imitate writes.
#[derive(Clone, PartialEq, Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5")]
    what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// `Summary` (tensorflow/core/framework/summary.proto).
#[derive(Clone, PartialEq, Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<Value>,
}

#[derive(Clone, PartialEq, Message)]
struct Value {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(message, optional, tag = "9")]
    metadata: Option<SummaryMetadata>,
    #[prost(oneof = "Kind", tags = "2, 8")]
    kind: Option<Kind>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum Kind {
    #[prost(float, tag = "2")]
    SimpleValue(f32),
    #[prost(message, tag = "8")]
    Tensor(TensorProto),
}

#[derive(Clone, PartialEq, Message)]
struct SummaryMetadata {
    #[prost(message, optional, tag = "1")]
    plugin_data: Option<PluginData>,
}

#[derive(Clone, PartialEq, Message)]
struct PluginData {
    #[prost(string, tag = "1")]
    plugin_name: String,
    #[prost(bytes = "vec", tag = "2")]
    content: Vec<u8>,
}

/// `TensorProto` (tensorflow/core/framework/tensor.proto): a scalar string here.
#[derive(Clone, PartialEq, Message)]
struct TensorProto {
    #[prost(int32, tag = "1")]
    dtype: i32,
    #[prost(message, optional, tag = "2")]
    tensor_shape: Option<TensorShape>,
    #[prost(bytes = "vec", repeated, tag = "8")]
    string_val: Vec<Vec<u8>>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorShape {}

/// `DT_STRING` of tensorflow/core/framework/types.proto.
const DT_STRING: i32 = 7;

/// The CRC TFRecord frames with: CRC-32C, rotated right by 15 bits, plus a constant.
fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// An open event file.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// A new event file under `dir` (made if missing), its version event written.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_owned())
            .ok()
            .filter(|h| !h.is_empty() && !h.contains('/'))
            .unwrap_or_else(|| "localhost".into());
        let name = format!(
            "events.out.tfevents.{}.{host}.{}.imitate",
            now() as u64,
            std::process::id()
        );
        let path = dir.join(name);
        let mut w = Self {
            out: BufWriter::new(File::create_new(&path)?),
            path,
        };
        w.write(&Event {
            wall_time: now(),
            step: 0,
            what: Some(What::FileVersion("brain.Event:2".into())),
        })?;
        w.out.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One TFRecord: length, masked CRC of the length, the event, masked CRC of it.
    fn write(&mut self, event: &Event) -> std::io::Result<()> {
        let data = event.encode_to_vec();
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(&data)?;
        self.out.write_all(&masked_crc(&data).to_le_bytes())
    }

    fn summary(&mut self, step: i64, value: Vec<Value>) -> std::io::Result<()> {
        self.write(&Event {
            wall_time: now(),
            step,
            what: Some(What::Summary(Summary { value })),
        })
    }

    /// `text` under `tag` for TensorBoard's text plugin (Markdown), flushed.
    pub fn text(&mut self, tag: &str, step: i64, text: &str) -> std::io::Result<()> {
        let value = Value {
            tag: tag.into(),
            metadata: Some(SummaryMetadata {
                plugin_data: Some(PluginData {
                    plugin_name: "text".into(),
                    content: Vec::new(),
                }),
            }),
            kind: Some(Kind::Tensor(TensorProto {
                dtype: DT_STRING,
                tensor_shape: Some(TensorShape {}),
                string_val: vec![text.as_bytes().to_vec()],
            })),
        };
        self.summary(step, vec![value])?;
        self.out.flush()
    }

    /// Scalars at `step` (non-finite ones left out: TensorBoard draws no point for them),
    /// flushed.
    pub fn scalars<'a>(
        &mut self,
        step: i64,
        values: impl IntoIterator<Item = (&'a str, f64)>,
    ) -> std::io::Result<()> {
        let value = values
            .into_iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(tag, v)| Value {
                tag: tag.into(),
                metadata: None,
                kind: Some(Kind::SimpleValue(v as f32)),
            })
            .collect();
        self.summary(step, value)?;
        self.out.flush()
    }
}

/// The run's event file, as the learner's [`crate::run_files::RunFiles`] keeps it.
pub struct RunBoard {
    writer: EventWriter,
    /// PPO steps its scalars by env steps, the others by labelled rows.
    by_env_steps: bool,
}

impl RunBoard {
    /// Opens a new event file under `<run>/tensorboard/` with the run's config as text.
    pub fn open(run: &Path, config_toml: &str, by_env_steps: bool) -> std::io::Result<Self> {
        let mut writer = EventWriter::create(&run.join("tensorboard"))?;
        // Markdown: the TOML as a code block.
        writer.text("config", 0, &format!("```toml\n{config_toml}\n```"))?;
        Ok(Self {
            writer,
            by_env_steps,
        })
    }

    pub fn path(&self) -> &Path {
        self.writer.path()
    }

    /// A finished round: every `log.csv` column (as log.csv writes it, read back) and the
    /// evaluation return's spread.
    pub fn round(&mut self, rec: &RoundRecord) -> std::io::Result<()> {
        let step = if self.by_env_steps {
            rec.env_steps
        } else {
            rec.samples as u64
        };
        let fields = rec.fields();
        let number = |name: &str| {
            fields
                .iter()
                .find(|(n, _)| *n == name)
                .and_then(|(_, t)| t.parse::<f64>().ok())
                .unwrap_or(f64::NAN)
        };
        let (mean, std) = (number("test_return_mean"), number("test_return_std"));
        let mut values: Vec<(&str, f64)> = fields
            .iter()
            .map(|(name, text)| (*name, text.parse::<f64>().unwrap_or(f64::NAN)))
            .collect();
        values.push(("eval/return_mean_minus_std", mean - std));
        values.push(("eval/return_mean_plus_std", mean + std));
        self.writer
            .scalars(i64::try_from(step).unwrap_or(i64::MAX), values)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The masked CRC of TFRecord's own example (TensorFlow's `crc32c` tests: the CRC-32C
    /// of 32 zero bytes is 0x8a9136aa).
    #[test]
    fn the_crc_is_crc32c_masked() {
        assert_eq!(crc32c::crc32c(&[0u8; 32]), 0x8a91_36aa);
        // ((0x8a9136aa >> 15) | (0x8a9136aa << 17)) + 0xa282ead8, mod 2^32, by hand.
        assert_eq!(masked_crc(&[0u8; 32]), 0x0fd7_fffa);
    }

    /// Every record frames what it holds: the length and both CRCs check, and the
    /// scalars decode back to their tags and values.
    #[test]
    fn records_frame_and_decode() {
        let dir = std::env::temp_dir().join(format!("imitate-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = EventWriter::create(&dir).unwrap();
        w.scalars(7, [("a", 1.5), ("nan", f64::NAN), ("b", -2.0)])
            .unwrap();
        w.text("config", 0, "x = 1").unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let mut events = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len = &bytes[at..at + 8];
            let n = u64::from_le_bytes(len.try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc(len));
            let data = &bytes[at + 12..at + 12 + n];
            let crc = u32::from_le_bytes(bytes[at + 12 + n..at + 16 + n].try_into().unwrap());
            assert_eq!(crc, masked_crc(data));
            events.push(Event::decode(data).unwrap());
            at += 16 + n;
        }
        assert_eq!(events.len(), 3);
        assert_eq!(
            events[0].what,
            Some(What::FileVersion("brain.Event:2".into()))
        );
        let Some(What::Summary(s)) = &events[1].what else {
            panic!("{:?}", events[1]);
        };
        assert_eq!(events[1].step, 7);
        let got: Vec<(&str, Option<Kind>)> = s
            .value
            .iter()
            .map(|v| (v.tag.as_str(), v.kind.clone()))
            .collect();
        assert_eq!(
            got,
            vec![
                ("a", Some(Kind::SimpleValue(1.5))),
                ("b", Some(Kind::SimpleValue(-2.0)))
            ]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
