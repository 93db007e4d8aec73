"""nbp.scenes"""
