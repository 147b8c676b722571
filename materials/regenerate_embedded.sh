#!/usr/bin/env bash
# Regenerates src/material/embedded.rs from the materials/ folder.
cd "$(dirname "$0")/.."
{
  echo "//! The library's graph files, embedded in the binary (generated from"
  echo "//! \`materials/\`; a test checks that this list matches the folder)."
  echo
  echo "/// \`(path under materials/, file text)\` for every library material."
  echo "pub static FILES: &[(&str, &str)] = &["
  for f in $(cd materials && ls */*.toml | sort); do
    echo "    (\"$f\", include_str!(\"../../materials/$f\")),"
  done
  echo "];"
} > src/material/embedded.rs
