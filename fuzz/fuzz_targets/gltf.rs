#![no_main]
//! The gltf reader on arbitrary bytes (through read_mesh, with the gltf hint).
use heatcorr_fuzz::mesh::io::Format;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    heatcorr_fuzz::read(data, Format::Gltf);
});
