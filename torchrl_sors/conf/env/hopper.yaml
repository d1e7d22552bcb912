# @package env
name: hopper
id: Hopper-v5
delay: 20
