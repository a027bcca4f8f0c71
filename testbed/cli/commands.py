"""Imports every module that registers sub-commands on `app`."""
