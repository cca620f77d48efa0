"""stereomamba.export"""
