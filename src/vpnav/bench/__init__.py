"""Benchmarks behind 'vpnav bench ...': each prints what it measured."""
