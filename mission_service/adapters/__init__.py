"""Thin I/O adapters (files, MAVLink, Zenoh). The core never imports from here."""
