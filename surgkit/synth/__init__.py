"""surgkit.synth"""
