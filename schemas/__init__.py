"""The wire contract: message Structs, key expressions and codecs."""
