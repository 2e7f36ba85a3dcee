"""What the flo services share: bus sessions, keys, message codec, service runtime, launcher."""

__version__ = "0.1.0"
