#![no_main]
//! The obj reader on arbitrary bytes (through read_mesh, with the obj hint).
use heatcorr_fuzz::mesh::io::Format;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    heatcorr_fuzz::read(data, Format::Obj);
});
