//! The library's graph files, embedded in the binary (generated from
//! `materials/`; a test checks that this list matches the folder).

/// `(path under materials/, file text)` for every library material.
pub static FILES: &[(&str, &str)] = &[
    (
        "bricks/red_bricks.toml",
        include_str!("../../materials/bricks/red_bricks.toml"),
    ),
    (
        "marble/carrara.toml",
        include_str!("../../materials/marble/carrara.toml"),
    ),
    (
        "metal/brushed_steel.toml",
        include_str!("../../materials/metal/brushed_steel.toml"),
    ),
    (
        "wood/oak.toml",
        include_str!("../../materials/wood/oak.toml"),
    ),
];
