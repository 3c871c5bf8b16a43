"""The CUT3R network: configuration, building blocks, encoder, decoders, pose memory and heads.

Everything here is a Flax Linen module or a pure helper used by one; nothing here knows about the
recurrence, the gates or files. See ``ARCHITECTURE.md`` for where each part sits in the data path.
"""
