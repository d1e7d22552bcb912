# @package env
name: swimmer
id: Swimmer-v5
delay: 20
