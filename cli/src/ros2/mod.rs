//! ROS 2 recordings without ROS: MCAP files (the `mcap` crate) of CDR
//! messages (`msgs`), and Foxglove's schemas for what objloc adds (`foxglove`).
//! `objloc bag` writes them, `objloc replay` reads and writes them.

pub mod foxglove;
pub mod msgs;

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use anyhow::{Context, Result};
use mcap::records::MessageHeader;

/// Topics objloc's bags use by default.
pub mod topics {
    /// Labelled LiDAR scans (PointCloud2 with a `label` field).
    pub const SCAN: &str = "/velodyne_points";
    /// Extracted object sets (PointCloud2: a point per object, x y z and `class`).
    pub const OBJECTS: &str = "/objloc/objects";
    pub const FIX: &str = "/gps/fix";
    pub const ODOMETRY: &str = "/odom";
    pub const GROUND_TRUTH: &str = "/ground_truth/pose";
}

/// An MCAP being written: channels by topic, messages in the order given.
pub struct BagWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: BTreeMap<String, u16>,
    sequence: u32,
}

impl<W: Write + Seek> BagWriter<W> {
    /// Starts an MCAP (ROS 2 profile, zstd chunks) on `w`.
    pub fn new(w: W) -> Result<Self> {
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("objloc ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .create(w)?;
        Ok(BagWriter { writer, channels: BTreeMap::new(), sequence: 0 })
    }

    /// Adds a channel: its topic, its schema (name, encoding, data) and its
    /// messages' encoding.
    pub fn channel(&mut self, topic: &str, schema: (&str, &str, &[u8]), message_encoding: &str) -> Result<()> {
        let id = self.writer.add_schema(schema.0, schema.1, schema.2)?;
        let ch = self.writer.add_channel(id, topic, message_encoding, &BTreeMap::new())?;
        self.channels.insert(topic.to_string(), ch);
        Ok(())
    }

    /// Adds a CDR channel of a ROS 2 message type.
    pub fn ros2_channel(&mut self, topic: &str, schema: &msgs::Schema) -> Result<()> {
        self.channel(topic, (schema.name, "ros2msg", schema.text().as_bytes()), "cdr")
    }

    /// Adds a JSON channel with a JSON schema (Foxglove's, or objloc's own).
    pub fn json_channel(&mut self, topic: &str, name: &str, schema: &serde_json::Value) -> Result<()> {
        self.channel(topic, (name, "jsonschema", serde_json::to_vec(schema)?.as_slice()), "json")
    }

    /// Writes a message's bytes on `topic` (a channel added before) at `ns`.
    pub fn write(&mut self, topic: &str, ns: u64, data: &[u8]) -> Result<()> {
        let channel_id = *self.channels.get(topic).with_context(|| format!("no channel {topic} was added"))?;
        self.sequence += 1;
        let header = MessageHeader { channel_id, sequence: self.sequence, log_time: ns, publish_time: ns };
        self.writer.write_to_known_channel(&header, data)?;
        Ok(())
    }

    /// Writes a CDR message.
    pub fn write_cdr<T: serde::Serialize>(&mut self, topic: &str, ns: u64, msg: &T) -> Result<()> {
        let data = msgs::to_cdr(msg).with_context(|| format!("encoding a message of {topic}"))?;
        self.write(topic, ns, &data)
    }

    /// Writes a JSON message.
    pub fn write_json(&mut self, topic: &str, ns: u64, msg: &serde_json::Value) -> Result<()> {
        self.write(topic, ns, &serde_json::to_vec(msg)?)
    }

    /// Writes a metadata record.
    pub fn metadata(&mut self, name: &str, values: BTreeMap<String, String>) -> Result<()> {
        self.writer.write_metadata(&mcap::records::Metadata { name: name.to_string(), metadata: values })?;
        Ok(())
    }

    /// Ends the file (summary, index, footer).
    pub fn finish(mut self) -> Result<()> {
        self.writer.finish()?;
        Ok(())
    }
}
