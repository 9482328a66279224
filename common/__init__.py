"""What both farside sites share: wire format, keys, transforms, camera models, sessions."""
