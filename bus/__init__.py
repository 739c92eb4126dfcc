"""The CAN link: DBC frames, codec (quantisation, alive counter, CRC-8), frame timing, channel model, buses."""
