#![no_main]
//! The ply reader on arbitrary bytes (through read_mesh, with the ply hint).
use heatcorr_fuzz::mesh::io::Format;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    heatcorr_fuzz::read(data, Format::Ply);
});
