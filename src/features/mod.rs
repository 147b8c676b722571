//! CNN feature extractors (a built-in random filter bank, pretrained VGG) for matching and the Gram loss.
