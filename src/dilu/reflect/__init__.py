"""Reflection: turning crashed episodes into corrected experiences."""
