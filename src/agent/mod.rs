//! The material agent: the prompt image and text, and a tolerant parser of its replies.
