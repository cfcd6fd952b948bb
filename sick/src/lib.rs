//! SICK `LMDscandata` codec (LMS1xx, LMS5xx, TiM, MRS1000 ...), CoLa-A (ASCII) and CoLa-B
//! (binary). What it reads and how is described in `docs/sick-data.md`; the beam geometry in `docs/frames.md`. Decoding is strict
//! and sequential: every field is read in order and the parse must end exactly at the
//! frame's end.
//!
//! - [`encode_scan`] writes one complete frame, byte for byte what a scanner sends.
//! - [`decode_frame`] decodes one frame; [`decode_stream`] / [`read_capture`] a whole
//!   recording, with duplicate removal, counter and stamp unwrapping and statistics;
//!   [`StreamDecoder`] the same while the bytes arrive.
//! - [`container`] finds the scanner's byte stream in a capture file: raw stream or CoLa-A
//!   text log, sick_scan_xd `.pcapng.json`, pcap / pcapng (TCP reassembled, [`pcap`]).
//! - [`device`] names the device family and what follows from it (layer unit, minimum
//!   range).

mod colaa;
mod colab;
mod fields;

pub mod capture;
pub mod container;
pub mod device;
pub mod error;
pub mod frame;
pub mod pcap;
pub mod stream;
pub mod telegram;

pub use capture::{
    decode_bytes, decode_stream, decode_stream_with, pcapng_json_stream, read_capture,
    read_capture_with, scanner_stream, Capture, DecodeOptions, DecodeStats, Layout, OnError,
    ScanRecord,
};
pub use container::{Connection, Container, Ignored, Location, Origin};
pub use device::{DeviceAnswers, Family};
pub use error::{CaptureError, DecodeError, EncodeError, ErrorKind, FrameError};
pub use frame::{
    answer_strings, decode_frame, encode_scan, encode_scan_into, frame_payload, xor_checksum,
    Telegram,
};
pub use stream::{StreamDecoder, StreamEnd};
pub use telegram::*;
