//! Image buffers and filters: masks, median, morphology, connected components.
