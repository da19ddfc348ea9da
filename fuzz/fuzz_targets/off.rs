#![no_main]
//! The off reader on arbitrary bytes (through read_mesh, with the off hint).
use heatcorr_fuzz::mesh::io::Format;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    heatcorr_fuzz::read(data, Format::Off);
});
