# Still air (the default, so default figures stay comparable). environment=windy turns wind on.
wind:
  enabled: false
