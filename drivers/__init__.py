"""The host end of the wire (message catalogue, codec, transports, device clients): see issue 3."""
