//! `diagnostic_msgs`.

use super::builtin::{Header, HEADER};
use super::{MsgDesc, RosMessage};
use serde::{Deserialize, Serialize};

/// `diagnostic_msgs/KeyValue`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/DiagnosticStatus`; `level` is an IDL `byte` (one octet).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}

/// `diagnostic_msgs/DiagnosticArray`, published on `/diagnostics`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

pub static KEY_VALUE: MsgDesc = MsgDesc {
    name: "diagnostic_msgs/msg/KeyValue",
    text: "string key\nstring value\n",
    deps: &[],
};
pub static DIAGNOSTIC_STATUS: MsgDesc = MsgDesc {
    name: "diagnostic_msgs/msg/DiagnosticStatus",
    text: "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\nstring message\nstring hardware_id\ndiagnostic_msgs/KeyValue[] values\n",
    deps: &[&KEY_VALUE],
};
pub static DIAGNOSTIC_ARRAY: MsgDesc = MsgDesc {
    name: "diagnostic_msgs/msg/DiagnosticArray",
    text: "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n",
    deps: &[&HEADER, &DIAGNOSTIC_STATUS],
};

impl RosMessage for KeyValue {
    const DESC: &'static MsgDesc = &KEY_VALUE;
}
impl RosMessage for DiagnosticStatus {
    const DESC: &'static MsgDesc = &DIAGNOSTIC_STATUS;
}
impl RosMessage for DiagnosticArray {
    const DESC: &'static MsgDesc = &DIAGNOSTIC_ARRAY;
}
