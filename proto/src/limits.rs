//! Transport limits shared by the server and its clients (HTTP/2 windows and frames, message
//! sizes): both sides must agree, so they live with the contract.

/// Largest request the server accepts (requests are small; images only flow back).
pub const MAX_REQUEST_BYTES: usize = 1 << 20;
/// Largest response it sends: a 1024 x 1024 RGB-D observation fits.
pub const MAX_RESPONSE_BYTES: usize = 16 << 20;
/// HTTP/2 flow-control window (stream and connection), both sides: an observation is ~0.4 MB at
/// 240 px, and the default 64 KiB window would cost several round trips per step.
pub const HTTP2_WINDOW: u32 = 16 << 20;
/// Largest HTTP/2 frame either side accepts: an observation travels in a few frames, not dozens
/// of the default 16 KiB ones.
pub const HTTP2_MAX_FRAME: u32 = (1 << 24) - 1;
