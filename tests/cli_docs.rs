//! docs/cli.md quotes `heatcorr <command> --help` for every command it documents: each quoted block
//! must be what the binary prints now (trailing spaces aside), so the reference never drifts from
//! the options.

use crate::common::repo;

#[test]
fn every_help_block_in_docs_cli_md_is_what_the_binary_prints() {
    let doc = std::fs::read_to_string(repo().join("docs/cli.md")).unwrap();
    let mut checked = 0;
    let mut rest = doc.as_str();
    while let Some(i) = rest.find("### `heatcorr ") {
        rest = &rest[i + "### `heatcorr ".len()..];
        let command: Vec<&str> = rest[..rest.find('`').unwrap()].split_whitespace().collect();
        let block = &rest[rest.find("```text\n").unwrap() + "```text\n".len()..];
        let quoted = &block[..block.find("\n```").unwrap()];
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"));
        cmd.args(&command).arg("--help");
        // clap prints the current value of each option's variable
        for (k, _) in std::env::vars() {
            if k.starts_with("HEATCORR_") {
                cmd.env_remove(k);
            }
        }
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "heatcorr {command:?} --help failed");
        let printed: Vec<String> = String::from_utf8_lossy(&out.stdout)
            .trim_end()
            .lines()
            .map(|l| l.trim_end().to_string())
            .collect();
        let quoted: Vec<&str> = quoted.lines().map(str::trim_end).collect();
        assert_eq!(
            quoted,
            printed,
            "docs/cli.md's block for `heatcorr {}` is not what --help prints",
            command.join(" ")
        );
        checked += 1;
    }
    assert!(
        checked >= 10,
        "only {checked} help blocks found in docs/cli.md"
    );
}
