"""Serving a Stage-2 policy to a robot: openpi's websocket wire format, one policy state per connection."""
