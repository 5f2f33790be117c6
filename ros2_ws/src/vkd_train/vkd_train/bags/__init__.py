"""KD bags: rosbag2 directories with one MCAP file (schema, writer, repair, provenance, reader)."""
