"""Readers: each turns a recording into surgkit Episodes and writes the HDF5 format."""
