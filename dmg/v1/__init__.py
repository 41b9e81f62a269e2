"""The wire contract ``dmg.v1`` compiled by protoc (see ``proto/generate.py``); never edit."""
