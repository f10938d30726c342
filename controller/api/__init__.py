"""Daemon HTTP/JSON API and GUI assets."""
