"""Pure codecs built from the spec: frames <-> typed messages, E2E alive counter + CRC-8."""
