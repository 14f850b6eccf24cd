"""Video data: readers, decoding and pairing, action-class labeling, sample data, the prepare job."""
